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


def _scene_block(world: DictConfig, cls: type, what: str):
    """``cls`` (a dataclass) from the world's ``scene`` block, whose keys must be its fields."""
    from dataclasses import fields

    given = OmegaConf.to_container(world.scene, resolve=True)
    names = {f.name for f in fields(cls)}
    if set(given) != names:
        raise ValueError(f"world.scene: keys {sorted(set(given) ^ names)} do not match {what} fields")
    return cls(**given)


def scene_config(world: DictConfig):
    """The world's SceneConfig from its ``scene`` block (every field must be given)."""
    from idol_rl.worlds.highway import SceneConfig

    return _scene_block(world, SceneConfig, "SceneConfig")


def navsim_sizes(world: DictConfig):
    """The NAVSIM world's Sizes from its ``scene`` block (every field must be given)."""
    from idol_rl.worlds.navsim.map_reader import Sizes

    return _scene_block(world, Sizes, "the NAVSIM world's Sizes")


def navsim_scene_filter(world: DictConfig, max_scenes: int | None):
    """The NAVSIM SceneFilter of ``world`` (frame_interval, has_route; a ``scene_filter``
    YAML's keys win) with at most ``max_scenes`` scenes (the smaller of it and the YAML's)."""
    from idol_rl.worlds.navsim.logs import SceneFilter

    defaults = {"frame_interval": world.frame_interval, "has_route": bool(world.has_route)}
    sf = SceneFilter.from_yaml(world.scene_filter, **defaults) if world.scene_filter else SceneFilter(**defaults)
    if max_scenes is not None:
        sf.max_scenes = max_scenes if sf.max_scenes is None else min(sf.max_scenes, max_scenes)
    return sf
