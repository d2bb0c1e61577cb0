"""idol_rl.trainers"""
