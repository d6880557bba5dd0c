"""rehyb_torch.stable"""
