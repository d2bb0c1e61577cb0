"""idol_rl.objectives"""
