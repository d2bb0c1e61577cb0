"""idol_rl.evaluation"""
