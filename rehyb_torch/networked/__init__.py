"""rehyb_torch.networked"""
