"""rehyb_torch.control"""
