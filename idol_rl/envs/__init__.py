"""idol_rl.envs"""
