"""MSE_eRTI of a result against its capture set, and the thesis's parameter search (§5.3).

The procedure of the thesis: fix the shininess alpha and the gloss model, find the kd that minimises
MSE_eRTI with ks = 0, then with that kd find the ks. :func:`run_quality` runs it for one swept
parameter:

``kd``
    MSE against kd for the plain PTM (constant), eRTI with ks = 0, and eRTI with G2 and with G3 at
    ks (given, or found by the procedure): the thesis's figs. 5.2 and 5.4.
``ks``
    kd at ks = 0, then MSE against ks at that kd for G2 and G3 (fig. 5.3).
``alpha``
    kd at ks = 0, then MSE against ks at that kd for each alpha (fig. 5.6).

Memory stays bounded: images are read one at a time, and the result's layers are read in blocks of
rows unless they fit in ``layer_budget`` bytes. A pass reads each image once and evaluates whole
curves exactly at once (:func:`mse_for_families`: eq. 4.8 is linear in kd and in ks, so the error of
a clipped rendering along a curve is piecewise quadratic), so a sweep's cost hardly grows with its grid.

Units: photos and renderings are divided by the input's full scale (255 or 65535) and renderings are
clipped to [0, 1] (a photo saturates), so MSE is in units of the full range squared.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ParameterError
from pipeline.io.capture import open_capture
from pipeline.io.result import open_result
from pipeline.lights import near_light_field
from pipeline.options import QualityOptions
from pipeline.quality import MSEAccumulator, line_sse
from pipeline.rbf import model_of
from pipeline.render import RenderParams, gloss_layer, luminance_line, shading_terms
from workers.quality.report import Curve, QualityReport, comparison, write_outputs

logger = logging.getLogger(__name__)

__all__ = ["Family", "Reading", "gloss_scale", "mse_for_families", "mse_for_params", "run_quality",
           "grid", "SWEEPS"]

SWEEPS = ("kd", "ks", "alpha")
DEFAULT_KD_GRID = (0.0, 2.5, 0.05)
DEFAULT_KS_GRID = (0.0, 3.0, 0.05)
DEFAULT_ALPHAS = (50.0, 75.0, 100.0)
RENDER_LAYERS = ("coefficients", "rgb", "normals", "g2", "g3", "classes")


def grid(start: float, stop: float, step: float) -> np.ndarray:
    """Values ``start, start + step, ..., stop`` (inclusive, rounded to 10 decimals)."""
    if not (np.isfinite(start) and np.isfinite(stop) and np.isfinite(step)) or step <= 0 or stop < start:
        raise ParameterError(f"grid {start}:{stop}:{step}: need start <= stop and step > 0")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    return np.round(start + step * np.arange(n), 10)


def gloss_scale(result, name: str) -> float:
    """Largest value of a gloss layer over the whole result (read by chunks), 1.0 if none is > 0."""
    arr = result.array(name)
    rows = arr.chunks[-2]
    top = 0.0
    for r0 in range(0, arr.shape[-2], rows):
        block = np.asarray(arr[r0:r0 + rows])
        if block.size:
            top = max(top, float(np.max(block)))
    return top if np.isfinite(top) and top > 0 else 1.0


def default_params(result, *, gloss: str = "g2", gloss_classes: Sequence[int] | None = None, **kw) -> RenderParams:
    """RenderParams for a result: its basis, the gloss layer's global maximum, its gloss classes
    (the result's ``gloss_classes`` attr unless ``gloss_classes`` is given)."""
    attrs = result.attrs
    classes = attrs.get("gloss_classes") if gloss_classes is None else list(gloss_classes)
    if gloss_classes is not None and "classes" not in result.layers:
        raise ParameterError(f"--gloss-classes: the result {result.path} has no 'classes' layer")
    use_classes = classes is not None and "classes" in result.layers and gloss != "none"
    scale = gloss_scale(result, gloss) if gloss != "none" and gloss in result.layers else 1.0
    return RenderParams(gloss=gloss, gloss_scale=scale, basis=str(attrs.get("basis") or "ptm"),
                        gloss_classes=tuple(classes) if use_classes else None, **kw)


def _check_pair(capture, result) -> None:
    if tuple(capture.shape) != (result.height, result.width):
        raise ParameterError(
            f"{capture.root}: images are {capture.width}x{capture.height} but the result {result.path} is "
            f"{result.width}x{result.height}; give the capture set the result was fitted from"
        )


def _row_blocks(result, block_rows: int, layer_budget: int):
    names = [n for n in RENDER_LAYERS if n in result.layers]
    per_row = sum(int(np.prod(result.array(n).shape[:-2])) * result.width * 8 for n in names)
    if per_row * result.height <= layer_budget:
        block_rows = result.height
    for r0 in range(0, result.height, block_rows):
        r1 = min(r0 + block_rows, result.height)
        yield slice(r0, r1), (lambda r0=r0, r1=r1: {n: np.asarray(result.array(n)[..., r0:r1, :]) for n in names})


class _Shading:
    """A block's light-dependent render factors under one light, made once per (mode, alpha,
    specular, basis), and its gloss layer once per gloss setting, for every parameter set asking."""

    def __init__(self, layers: dict, light, model):
        self.layers, self.light, self.model = layers, light, model
        self.terms: dict[tuple, Any] = {}
        self.glosses: dict[tuple, np.ndarray] = {}

    def of(self, p: RenderParams) -> tuple[Any, np.ndarray | None]:
        """``(terms, gloss)`` for rendering ``p`` (gloss None outside the eRTI mode)."""
        erti = p.mode == "erti"
        key = (erti, p.alpha if erti else None, p.specular if erti else None, p.basis)
        if key not in self.terms:
            self.terms[key] = shading_terms(self.layers, self.light, basis=p.basis, alpha=p.alpha,
                                            specular=p.specular, need_normals=erti, model=self.model,
                                            coloured=False)
        if not erti:
            return self.terms[key], None
        gkey = (p.gloss, p.gloss_scale, p.gloss_classes)
        if gkey not in self.glosses:
            self.glosses[gkey] = gloss_layer(self.layers, p)
        return self.terms[key], self.glosses[gkey]


@dataclass(frozen=True)
class Reading:
    """Which of a capture's lights a pass compares (``lights``: indices, default all), and how it
    reads the result's layers: ``block_rows`` rows at a time unless they fit in ``layer_budget`` bytes."""

    lights: Sequence[int] | None = None
    block_rows: int = 256
    layer_budget: int = 256 * 2**20

    def indices(self, count: int) -> list[int]:
        return list(range(count)) if self.lights is None else [int(i) for i in self.lights]


@dataclass(frozen=True)
class Family:
    """Parameter sets that differ only in one linear coefficient: ``base`` with ``vary`` set to each of ``values``.

    ``vary`` is ``"kd"`` or ``"ks"`` (eq. 4.8 is linear in each), or None for ``base`` alone.
    """

    base: RenderParams
    vary: str | None = None
    values: tuple[float, ...] = (0.0,)

    def params(self) -> list[RenderParams]:
        if self.vary is None:
            return [self.base]
        return [replace(self.base, **{self.vary: float(v)}) for v in self.values]

    def __len__(self) -> int:
        return 1 if self.vary is None else len(self.values)


def _blocks_of_images(capture, result, indices, reading: Reading, progress):
    """Yield (layers, light, observed (C, row, col) float64 in full-range units, falloff or None) per block per image."""
    full = float(np.iinfo(capture.dtype).max)
    blocks = list(_row_blocks(result, reading.block_rows, reading.layer_budget))
    cached = blocks[0][1]() if len(blocks) == 1 else None
    positions = capture.meta.light_positions
    for step, i in enumerate(indices):
        observed = np.moveaxis(capture.read(i), -1, 0).astype(np.float64) / full  # (C, row, col)
        for rows, load in blocks:
            layers = cached if cached is not None else load()
            light, falloff = capture.lights[i], None
            if positions:
                # near lights, as the fit saw them: per-pixel directions, and samples divided by the
                # relative irradiance, so the rendering is multiplied by it to compare with the photo
                fld = near_light_field(np.asarray(positions[i:i + 1], dtype=np.float64), capture.shape, rows,
                                       vignetting_focal=capture.meta.focal_length_px, dtype=np.float64)
                light, falloff = fld.directions[0], fld.falloff[0]
            yield layers, light, observed[:, rows], falloff
        if progress is not None:
            progress((step + 1) / len(indices), f"image {step + 1}/{len(indices)}")


def _factor(capture, result) -> float:
    lum_scale = float(result.attrs.get("luminance_scale") or 0.0)
    if not np.isfinite(lum_scale) or lum_scale <= 0:
        raise ParameterError(f"{result.path}: luminance_scale attr is {lum_scale!r}; the result is incomplete, fit again")
    return lum_scale / float(np.iinfo(capture.dtype).max)


def mse_for_families(
    capture,
    result,
    families: Sequence[Family],
    *,
    reading: Reading = Reading(),
    progress: Callable[[float, str], None] | None = None,
) -> list[np.ndarray]:
    """MSE_eRTI for whole families of parameter sets, each evaluated exactly in one pass.

    Along a family the rendering of a pixel and channel is ``min((a + t b) w, 1)`` with ``t`` the
    varied coefficient (eq. 4.8 is linear in kd and in ks, and every term is >= 0), so its squared
    error is a quadratic in ``t`` up to the ``t`` where it saturates and a constant after. Binning
    the pixels by that ``t`` over the grid gives the error at every grid value from four weighted
    counts: the cost per image does not grow with the grid.

    Parameters
    ----------
    capture, result, reading, progress
        As :func:`mse_for_params`.
    families : sequence of Family

    Returns
    -------
    list of (len(family),) ndarrays of float64
        MSE in units of the full range squared.
    """
    _check_pair(capture, result)
    if capture.channels == 1:  # grey: the channel mean of clipped channels is not one line; go per set
        flat = [p for f in families for p in f.params()]
        values = mse_for_params(capture, result, flat, reading=reading, progress=progress)
        return list(np.split(values, np.cumsum([len(f) for f in families])[:-1]))
    for f in families:
        if f.vary not in (None, "kd", "ks"):
            raise ParameterError(f"family vary={f.vary!r}: only kd or ks (eq. 4.8 is linear in them)")
        if f.vary is not None and (np.any(np.diff(f.values) <= 0) or min(f.values) < 0):
            raise ParameterError(f"family values for {f.vary}: must be increasing and >= 0")
    factor = _factor(capture, result)
    indices = reading.indices(len(capture))
    sse = [np.zeros(len(f)) for f in families]
    count = 0
    model = _model(result)
    for layers, light, obs, falloff in _blocks_of_images(capture, result, indices, reading, progress):
        w = np.asarray(layers["rgb"], dtype=np.float64) * factor
        if falloff is not None:
            w = w * falloff[np.newaxis]
        shading = _Shading(layers, light, model)
        for f, acc in zip(families, sse):
            terms, gloss = shading.of(f.base)
            a, b = luminance_line(terms, f.base, gloss, vary=f.vary)
            values = np.asarray(f.values if f.vary is not None else (0.0,), dtype=np.float64)
            acc += line_sse(a, b, w, obs, values)
        count += obs.size
    return [acc / count for acc in sse]


def mse_for_params(
    capture,
    result,
    params: Sequence[RenderParams],
    *,
    reading: Reading = Reading(),
    progress: Callable[[float, str], None] | None = None,
) -> np.ndarray:
    """MSE_eRTI of the result rendered with each parameter set against the capture's photos.

    Parameters
    ----------
    capture : pipeline.io.capture.CaptureSet
    result : pipeline.io.result.Result
    params : sequence of RenderParams
    reading : Reading
        Which of the capture's lights to compare, and how the result's layers are read.
        With near lights (``light_positions`` in capture.json) each pixel gets its own direction
        and the rendering is multiplied by the light's relative irradiance (the fit divided by it).
    progress : callable(fraction, step), optional

    Returns
    -------
    (len(params),) ndarray of float64
        MSE in units of the full range squared.
    """
    _check_pair(capture, result)
    if not params:
        raise ParameterError("params: give at least one parameter set")
    factor = _factor(capture, result)
    indices = reading.indices(len(capture))
    acc = MSEAccumulator(len(params))
    model = _model(result)
    for layers, light, obs, falloff in _blocks_of_images(capture, result, indices, reading, progress):
        _accumulate(acc, params, layers, light, obs.astype(np.float32), factor, falloff, model)
    return acc.values()


def _model(result):
    """A learnt basis's model (None for a closed-form basis). Its shading terms are taken per channel
    and uncoloured (``coloured=False``), so the colour weight below applies to every basis alike."""
    try:
        return model_of(result.attrs)
    except ParameterError as exc:
        raise ParameterError(f"{result.path}: {exc}") from None


def _accumulate(acc: MSEAccumulator, params, layers, light, obs: np.ndarray, factor: float,
                falloff: np.ndarray | None = None, model=None) -> None:
    """Add one block of one image to every curve (eq. 4.8 by :func:`pipeline.render.luminance_line`).

    The light-dependent factors are computed once per (alpha, specular) and the gloss once per gloss
    setting. Renderings are >= 0 already (every term is), so only the upper clip (saturation) is applied.
    """
    weight = np.asarray(layers["rgb"], dtype=np.float32) * np.float32(factor)  # (3, row, col)
    if falloff is not None:
        weight = weight * falloff.astype(np.float32)[np.newaxis]
    grey = obs.shape[0] == 1
    shading = _Shading(layers, light, model)
    for j, p in enumerate(params):
        terms, gloss = shading.of(p)
        lum = luminance_line(terms, p, gloss)[0].astype(np.float32)
        rendered = lum[np.newaxis] * weight
        np.minimum(rendered, np.float32(1.0), out=rendered)
        if grey:
            rendered = rendered.mean(axis=0, keepdims=True)
        rendered -= obs
        flat = rendered.ravel()
        acc.sse[j] += float(np.dot(flat.astype(np.float64), flat.astype(np.float64)))
        acc.count[j] += flat.size


def _kd_stage(capture, result, base: RenderParams, kds, run) -> list[Curve]:
    ptm, ks0 = run([Family(replace(base, mode="ptm")), Family(replace(base, ks=0.0), "kd", tuple(kds))], "kd at ks = 0")
    return [Curve("ptm", "kd", kds, np.full(len(kds), ptm[0])), Curve("erti ks=0", "kd", kds, ks0)]


def _alpha_stage(report: QualityReport, base: RenderParams, gloss: str, kd: float, kss, alphas, run) -> None:
    """ks swept at ``kd`` for every alpha: which alpha gives the lowest MSE."""
    fams = [Family(replace(base, alpha=float(a), kd=kd), "ks", tuple(kss)) for a in alphas]
    values = run(fams, f"ks at kd = {kd:g}")
    curves = [Curve(f"erti {gloss} alpha={a:g}", "ks", kss, values[k]) for k, a in enumerate(alphas)]
    report.curves["alpha"] = curves
    mins = {f"{a:g}": {"ks": c.minimum.x, "mse": c.minimum.y} for a, c in zip(alphas, curves)}
    best_alpha = min(mins, key=lambda a: mins[a]["mse"])
    report.summary.update({"ks_min_by_alpha": mins, "alpha_best": float(best_alpha)})
    report.summary["note_alpha"] = (f"lowest MSE at alpha = {best_alpha} (ks = {mins[best_alpha]['ks']:g}); "
                                    f"kd = {kd:g} from the ks = 0 search")


def _ks_stage(report: QualityReport, base: dict, gloss: str, kd: float, kss, run) -> float:
    """ks swept at ``kd`` with G2 and with G3; returns the best ks of ``gloss``."""
    fams = [Family(replace(base[g], kd=kd), "ks", tuple(kss)) for g in ("g2", "g3")]
    values = run(fams, f"ks at kd = {kd:g}")
    curves = [Curve(f"erti {g} kd={kd:g}", "ks", kss, values[k]) for k, g in enumerate(("g2", "g3"))]
    report.curves["ks"] = curves
    report.summary.update({f"ks_min_{g}": c.minimum.x for g, c in zip(("g2", "g3"), curves)})
    report.summary.update({f"mse_min_{g}": c.minimum.y for g, c in zip(("g2", "g3"), curves)})
    return report.summary[f"ks_min_{gloss}"]


def _erti_kd_stage(report: QualityReport, base: dict, kd_curves: list[Curve], ks_ref: float, kds, run) -> None:
    """kd swept at ``ks_ref`` with G2 and with G3, compared with PTM and ks = 0."""
    fams = [Family(replace(base[g], ks=ks_ref), "kd", tuple(kds)) for g in ("g2", "g3")]
    values = run(fams, f"kd at ks = {ks_ref:g}")
    g2c = Curve(f"erti g2 ks={ks_ref:g}", "kd", kds, values[0])
    g3c = Curve(f"erti g3 ks={ks_ref:g}", "kd", kds, values[1])
    report.curves["kd"] = kd_curves + [g2c, g3c]
    ptm = kd_curves[0].mse
    report.summary.update(comparison(kds, ptm, kd_curves[1].mse, g2c.mse, g3c.mse, ks_ref))


def run_quality(capture_path, result_path, options: QualityOptions | None = None, *, out_dir: str | Path | None = None,
                progress: Callable[[float, str], None] | None = None) -> QualityReport:
    """Run the thesis's MSE_eRTI procedure (§5.3) for one swept parameter; optionally write CSV + PNG.

    Parameters
    ----------
    capture_path, result_path : path
        The capture set (the photos O_i) and a result fitted from it.
    options : QualityOptions
        The swept parameter, the rendering parameters held fixed, the grids, the lights compared.
    out_dir : path, optional
        Folder for ``quality_<stage>.csv``, ``quality_<stage>.png`` and ``quality.json`` (all
        written to a temporary sibling first, then moved in; other files there are kept).
    progress : callable(fraction, step), optional

    Returns
    -------
    QualityReport
    """
    opts = options if options is not None else QualityOptions()
    sweep, alpha, gloss, specular, ks = opts.sweep, opts.alpha, opts.gloss, opts.specular, opts.ks
    lights, block_rows, alphas = opts.lights, opts.block_rows, opts.alphas
    capture = open_capture(capture_path)
    result = open_result(result_path)
    _check_pair(capture, result)
    for name in ("coefficients", "rgb", "normals", "g2", "g3"):
        if name not in result.layers:
            raise ParameterError(f"{result.path}: the result has no {name!r} layer; MSE_eRTI needs it")
    kds, kss = grid(*opts.kd_grid), grid(*opts.ks_grid)
    base = {g: default_params(result, gloss=g, alpha=alpha, specular=specular, ka=opts.ka, ambient=opts.ambient,
                              gloss_classes=opts.gloss_classes) for g in ("g2", "g3")}
    n_passes = {"kd": 2 if ks is not None else 3, "ks": 2, "alpha": 2}[sweep]
    done = [0]

    def run(families, step):
        def sub(fraction, what):
            if progress is not None:
                progress((done[0] + fraction) / n_passes, f"{step}: {what}")
        values = mse_for_families(capture, result, families, reading=Reading(lights, block_rows), progress=sub)
        done[0] += 1
        logger.info("%s: %d parameter sets done", step, sum(len(f) for f in families))
        return values

    report = QualityReport(sweep)
    kd_curves = _kd_stage(capture, result, base[gloss], kds, run)
    report.curves["kd"] = kd_curves
    kd_best = kd_curves[1].minimum
    report.summary.update({"kd_min_ks0": kd_best.x, "mse_min_ks0": kd_best.y, "kd_min_interior": kd_best.interior,
                           "mse_ptm": float(kd_curves[0].mse[0]), "alpha": alpha, "gloss": gloss,
                           "specular": specular, "luminance_scale": result.attrs.get("luminance_scale"),
                           "gloss_classes": None if base[gloss].gloss_classes is None else list(base[gloss].gloss_classes)})

    if sweep == "alpha":
        _alpha_stage(report, base[gloss], gloss, kd_best.x, kss, alphas, run)
    elif sweep == "ks" or ks is None:
        ks_chosen = _ks_stage(report, base, gloss, kd_best.x, kss, run)
    if sweep == "kd":
        _erti_kd_stage(report, base, kd_curves, float(ks) if ks is not None else float(ks_chosen), kds, run)
    if out_dir is not None:
        write_outputs(report, Path(out_dir))
    return report
