"""idol_rl.collectors"""
