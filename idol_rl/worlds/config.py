"""A world's configuration block (``configs/world/*.yaml``) as the library's types."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from idol_rl.data.keys import Family


def families(names) -> list[Family] | None:
    """``world.families`` (names, or null for all) as Family values; an unknown name is a ValueError."""
    if names is None:
        return None
    out = []
    for n in names:
        try:
            out.append(Family[str(n).upper()])
        except KeyError:
            raise ValueError(f"world.families: {n!r} is not one of {[f.name.lower() for f in Family]}") from None
    return out


def scene_config(world: DictConfig):
    """The world's SceneConfig from its ``scene`` block (every field must be given)."""
    from dataclasses import fields

    from idol_rl.worlds.highway import SceneConfig

    given = OmegaConf.to_container(world.scene, resolve=True)
    names = {f.name for f in fields(SceneConfig)}
    if set(given) != names:
        raise ValueError(f"world.scene: keys {sorted(set(given) ^ names)} do not match SceneConfig fields")
    return SceneConfig(**given)
