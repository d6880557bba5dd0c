"""rehyb_torch.fes"""
