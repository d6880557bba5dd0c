"""rehyb_torch.loggp"""
