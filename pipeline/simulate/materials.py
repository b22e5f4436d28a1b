"""The material library: Lambertian albedo plus a Blinn-Phong lobe, and a fixed id per material.

Ids are stable across scenes (``MATERIAL_IDS``), so ``truth/materials.npy`` means the same in every
simulation; ``truth.json`` lists the names. A scene's ``[materials.NAME]`` table replaces a
library entry or adds one (new names get ids after the library's).
"""

from __future__ import annotations

from pipeline.simulate.scene import MaterialSpec, Scene

_GOLD_SPEC = (0.85 * 1.0, 0.85 * 0.78, 0.85 * 0.34)

LIBRARY: dict[str, MaterialSpec] = {
    "grout": MaterialSpec(albedo=(0.42, 0.40, 0.36), jitter=0.05),
    "stone": MaterialSpec(
        albedo=(0.55, 0.50, 0.42),
        palette=[(0.62, 0.58, 0.50), (0.70, 0.68, 0.64), (0.55, 0.30, 0.20), (0.45, 0.42, 0.38),
                 (0.60, 0.48, 0.25), (0.30, 0.38, 0.30)],
        jitter=0.06,
    ),
    "glass": MaterialSpec(
        albedo=(0.10, 0.20, 0.45),
        ks=(0.55, 0.55, 0.55),
        exponent=120.0,
        palette=[(0.08, 0.15, 0.45), (0.10, 0.35, 0.20), (0.45, 0.08, 0.08), (0.12, 0.35, 0.40),
                 (0.40, 0.30, 0.05)],
        jitter=0.08,
    ),
    "gold": MaterialSpec(albedo=(0.30, 0.21, 0.06), ks=_GOLD_SPEC, exponent=60.0, jitter=0.03),
    "paper": MaterialSpec(albedo=(0.80, 0.78, 0.72)),
    "leaf": MaterialSpec(albedo=(0.16, 0.32, 0.08), jitter=0.05),
    "vein": MaterialSpec(albedo=(0.35, 0.45, 0.15)),
    "silver": MaterialSpec(albedo=(0.35, 0.35, 0.36), ks=(0.70, 0.70, 0.72), exponent=40.0),
    "bronze": MaterialSpec(albedo=(0.30, 0.18, 0.10), ks=(0.65, 0.45, 0.30), exponent=35.0),
    "chart": MaterialSpec(
        albedo=(0.5, 0.5, 0.5),
        # linear-light values of the 24 patches of a ColorChecker-like chart (row by row)
        palette=[(0.17, 0.09, 0.06), (0.54, 0.30, 0.22), (0.12, 0.19, 0.34), (0.10, 0.15, 0.06),
                 (0.23, 0.21, 0.44), (0.13, 0.52, 0.41), (0.68, 0.20, 0.03), (0.07, 0.11, 0.39),
                 (0.54, 0.08, 0.12), (0.11, 0.04, 0.14), (0.33, 0.50, 0.05), (0.74, 0.36, 0.02),
                 (0.03, 0.05, 0.29), (0.06, 0.29, 0.07), (0.44, 0.03, 0.04), (0.79, 0.58, 0.01),
                 (0.50, 0.08, 0.30), (0.00, 0.24, 0.37), (0.88, 0.88, 0.86), (0.58, 0.59, 0.58),
                 (0.36, 0.36, 0.36), (0.19, 0.19, 0.19), (0.09, 0.09, 0.09), (0.03, 0.03, 0.03)],
    ),
    "card": MaterialSpec(albedo=(0.03, 0.03, 0.03)),
    "white": MaterialSpec(albedo=(0.90, 0.90, 0.90)),
    "sphere": MaterialSpec(albedo=(0.01, 0.01, 0.01), ks=(0.9, 0.9, 0.9), exponent=2000.0),
    "black-glass": MaterialSpec(albedo=(0.015, 0.015, 0.015), ks=(0.35, 0.35, 0.35), exponent=150.0, jitter=0.2),
}

MATERIAL_IDS: dict[str, int] = {name: i for i, name in enumerate(LIBRARY)}


def scene_materials(scene: Scene) -> tuple[dict[str, MaterialSpec], dict[str, int]]:
    """The library with the scene's ``[materials]`` merged in, and the id of every name."""
    mats = dict(LIBRARY)
    ids = dict(MATERIAL_IDS)
    for name, spec in scene.materials.items():
        mats[name] = spec
        if name not in ids:
            ids[name] = len(ids)
    if len(ids) > 255:
        raise ValueError("at most 255 materials")
    return mats, ids
