"""The simulator: scenes (TOML/JSON) -> capture sets of uint16 images + the truth.

>>> from pipeline.simulate import load_scene, render, write_simulation
>>> sim = render(load_scene("mosaic", {"size": [64, 64]}))
>>> sim.images.shape[0] >= 24
True

Only the effects a scene names are rendered (and cost time). See ``docs/SCENES.md``.
"""

from pipeline.simulate.campaign import Campaign, Tile, render_campaign
from pipeline.simulate.renderer import Simulation, render_scene
from pipeline.simulate.scene import Scene, list_presets, load_scene
from pipeline.simulate.writer import write_simulation


def render(scene: Scene, *, lazy: bool = False) -> Simulation | Campaign:
    """Render ``scene``: a :class:`Simulation`, or a :class:`Campaign` when the scene has a
    ``[campaign]`` table (its tiles are always lazy). ``lazy``: :func:`render_scene`."""
    if scene.campaign is not None:
        return render_campaign(scene)
    return render_scene(scene, lazy=lazy)


__all__ = ["Campaign", "Scene", "Simulation", "Tile", "list_presets", "load_scene", "render",
           "write_simulation"]
