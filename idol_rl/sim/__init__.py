"""idol_rl.sim"""
