"""idol_rl.modules"""
