"""idol_rl.sensors"""
