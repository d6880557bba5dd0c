"""rehyb_torch.lagrangian"""
