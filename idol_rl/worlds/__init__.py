"""idol_rl.worlds"""
