"""TorchRL wrappers of the gymnasium environments."""

from __future__ import annotations


def make_drive_env(env_id: str = "idol_rl/Drive-v0", device: str = "cpu", **kwargs):
    """``torchrl.envs.GymEnv`` of a registered idol-rl environment.

    A plain module-level function of picklable arguments, so TorchRL's multi-process
    collectors can call it in their (spawned) workers: importing idol_rl.envs there
    registers the ids before gymnasium looks them up.
    """
    from torchrl.envs import GymEnv

    import idol_rl.envs  # noqa: F401  (registers the ids in this process)

    return GymEnv(env_id, device=device, **kwargs)
