"""Built-in scenes, one TOML file each (``warpmag scenes`` lists them)."""

from importlib import resources


def scene_names() -> list[str]:
    """Return the names of the built-in scenes, sorted."""
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))


def scene_path(name: str):
    """Return a traversable path to the built-in scene ``name`` (without ``.toml``)."""
    return resources.files(__name__) / f"{name}.toml"
