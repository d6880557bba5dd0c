"""rehyb_torch.gp"""
