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

import csv
import json
import logging
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ParameterError
from pipeline.quality import CurveMinimum, MSEAccumulator, curve_minimum, psnr
from pipeline.render import RenderParams, gloss_layer, shading_terms

logger = logging.getLogger(__name__)

__all__ = ["Curve", "Family", "QualityReport", "gloss_scale", "mse_for_families", "mse_for_params", "run_quality",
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


def _blocks_of_images(capture, result, indices, block_rows, layer_budget, progress):
    """Yield (layers, light, observed (C, row, col) float64 in full-range units, falloff or None) per block per image."""
    full = float(np.iinfo(capture.dtype).max)
    blocks = list(_row_blocks(result, block_rows, layer_budget))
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
                from pipeline.lights import near_light_field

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
    lights: Sequence[int] | None = None,
    block_rows: int = 256,
    layer_budget: int = 256 * 2**20,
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
    capture, result, lights, block_rows, layer_budget, progress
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
        values = mse_for_params(capture, result, flat, lights=lights, block_rows=block_rows,
                                layer_budget=layer_budget, progress=progress)
        return list(np.split(values, np.cumsum([len(f) for f in families])[:-1]))
    for f in families:
        if f.vary not in (None, "kd", "ks"):
            raise ParameterError(f"family vary={f.vary!r}: only kd or ks (eq. 4.8 is linear in them)")
        if f.vary is not None and (np.any(np.diff(f.values) <= 0) or min(f.values) < 0):
            raise ParameterError(f"family values for {f.vary}: must be increasing and >= 0")
    factor = _factor(capture, result)
    indices = list(range(len(capture))) if lights is None else [int(i) for i in lights]
    sse = [np.zeros(len(f)) for f in families]
    count = 0
    model = _model(result)
    for layers, light, obs, falloff in _blocks_of_images(capture, result, indices, block_rows, layer_budget, progress):
        w = np.asarray(layers["rgb"], dtype=np.float64) * factor
        if falloff is not None:
            w = w * falloff[np.newaxis]
        terms: dict[tuple, Any] = {}
        glosses: dict[tuple, Any] = {}
        for f, acc in zip(families, sse):
            p = f.base
            erti = p.mode == "erti"
            key = (erti, p.alpha if erti else None, p.specular if erti else None, p.basis)
            if key not in terms:
                terms[key] = shading_terms(layers, light, basis=p.basis, alpha=p.alpha, specular=p.specular,
                                           need_normals=erti, model=model, coloured=False)
            t = terms[key]
            if not erti:
                a, b = t.matte, np.zeros_like(t.matte)
            else:
                gkey = (p.gloss, p.gloss_scale, p.gloss_classes)
                if gkey not in glosses:
                    glosses[gkey] = gloss_layer(layers, p)
                g = glosses[gkey]
                diffuse = t.matte * t.cosine
                spec = t.matte * g * t.specular if g is not None else np.zeros_like(diffuse)
                ambient = p.ka * p.ambient
                if f.vary == "kd":
                    a, b = ambient + p.ks * spec, diffuse
                elif f.vary == "ks":
                    a, b = ambient + p.kd * diffuse, spec
                else:
                    a, b = ambient + p.kd * diffuse + p.ks * spec, np.zeros_like(diffuse)
            values = np.asarray(f.values if f.vary is not None else (0.0,), dtype=np.float64)
            acc += _line_sse(a, b, w, obs, values)
        count += obs.size
    return [acc / count for acc in sse]


def _line_sse(a: np.ndarray, b: np.ndarray, w: np.ndarray, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sum over pixels and channels of ``(obs - min((a + t_k b) w, 1))^2`` for every ``t_k`` (increasing)."""
    aw = (a[np.newaxis] * w).ravel()
    c = (b[np.newaxis] * w).ravel()
    o = obs.ravel()
    e = o - aw
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # +inf: never saturates
        t_sat = np.where(c > 0, (1.0 - aw) / np.where(c > 0, c, 1.0), np.where(aw < 1.0, np.inf, -np.inf))
    n = len(t)
    k = np.searchsorted(t, t_sat, side="left")  # unsaturated at grid values t_j, j < k
    e2 = np.bincount(k, weights=e * e, minlength=n + 1)
    ec = np.bincount(k, weights=e * c, minlength=n + 1)
    c2 = np.bincount(k, weights=c * c, minlength=n + 1)
    sat = np.bincount(k, weights=(o - 1.0) ** 2, minlength=n + 1)
    # pixels with k > j are unsaturated at t_j; those with k <= j are saturated
    above = lambda v: np.cumsum(v[::-1])[::-1][1:]  # noqa: E731  above(v)[j] = sum_{k > j} v[k]
    return above(e2) - 2.0 * t * above(ec) + t * t * above(c2) + np.cumsum(sat)[:n]


def mse_for_params(
    capture,
    result,
    params: Sequence[RenderParams],
    *,
    lights: Sequence[int] | None = None,
    block_rows: int = 256,
    layer_budget: int = 256 * 2**20,
    progress: Callable[[float, str], None] | None = None,
) -> np.ndarray:
    """MSE_eRTI of the result rendered with each parameter set against the capture's photos.

    Parameters
    ----------
    capture : pipeline.io.capture.CaptureSet
    result : pipeline.io.result.Result
    params : sequence of RenderParams
    lights : sequence of int, optional
        Indices of the capture's lights to compare (default: all).
        With near lights (``light_positions`` in capture.json) each pixel gets its own direction
        and the rendering is multiplied by the light's relative irradiance (the fit divided by it).
    block_rows : int
        Rows of result layers read at a time when they do not fit in ``layer_budget`` bytes.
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
    indices = list(range(len(capture))) if lights is None else [int(i) for i in lights]
    acc = MSEAccumulator(len(params))
    model = _model(result)
    for layers, light, obs, falloff in _blocks_of_images(capture, result, indices, block_rows, layer_budget, progress):
        _accumulate(acc, params, layers, light, obs.astype(np.float32), factor, falloff, model)
    return acc.values()


def _model(result):
    """A learnt basis's model (None for a closed-form basis). Its shading terms are taken per channel
    and uncoloured (``coloured=False``), so the colour weight below applies to every basis alike."""
    from pipeline.rbf import model_of

    try:
        return model_of(result.attrs)
    except ParameterError as exc:
        raise ParameterError(f"{result.path}: {exc}") from None


def _accumulate(acc: MSEAccumulator, params, layers, light, obs: np.ndarray, factor: float,
                falloff: np.ndarray | None = None, model=None) -> None:
    """Add one block of one image to every curve (eq. 4.8 as :func:`pipeline.render.compose`, in float32).

    The light-dependent factors are computed once per (alpha, specular) and the gloss once per gloss
    setting; each parameter set then costs a few array operations. Renderings are >= 0 already
    (every term is), so only the upper clip (saturation) is applied.
    """
    weight = np.asarray(layers["rgb"], dtype=np.float32) * np.float32(factor)  # (3, row, col)
    if falloff is not None:
        weight = weight * falloff.astype(np.float32)[np.newaxis]
    grey = obs.shape[0] == 1
    terms: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
    glosses: dict[tuple, np.ndarray | None] = {}
    spec: dict[tuple, np.ndarray] = {}
    for j, p in enumerate(params):
        erti = p.mode == "erti"
        key = (erti, p.alpha if erti else None, p.specular if erti else None, p.basis)
        if key not in terms:
            t = shading_terms(layers, light, basis=p.basis, alpha=p.alpha, specular=p.specular, need_normals=erti,
                              model=model, coloured=False)
            terms[key] = (t.matte.astype(np.float32), (t.matte * t.cosine).astype(np.float32),
                          (t.matte * t.specular).astype(np.float32))
        matte, diffuse, specular = terms[key]
        if not erti:
            lum = matte
        else:
            lum = np.float32(p.kd) * diffuse
            gkey = (p.gloss, p.gloss_scale, p.gloss_classes)
            if gkey not in glosses:
                glosses[gkey] = gloss_layer(layers, p)
            if glosses[gkey] is not None and p.ks > 0:
                skey = key + gkey
                if skey not in spec:
                    spec[skey] = (glosses[gkey] * specular).astype(np.float32)
                lum += np.float32(p.ks) * spec[skey]
            if p.ka * p.ambient > 0:
                lum += np.float32(p.ka * p.ambient)
        rendered = lum[np.newaxis] * weight
        np.minimum(rendered, np.float32(1.0), out=rendered)
        if grey:
            rendered = rendered.mean(axis=0, keepdims=True)
        rendered -= obs
        flat = rendered.ravel()
        acc.sse[j] += float(np.dot(flat.astype(np.float64), flat.astype(np.float64)))
        acc.count[j] += flat.size


@dataclass(frozen=True)
class Curve:
    """One MSE curve: ``mse[k]`` at ``x[k]`` of the swept parameter ``x_name``."""

    name: str
    x_name: str
    x: np.ndarray
    mse: np.ndarray

    @property
    def minimum(self) -> CurveMinimum:
        return curve_minimum(self.x, self.mse)


@dataclass
class QualityReport:
    """What :func:`run_quality` found: the curves of each stage and the minima, as the thesis reports."""

    sweep: str
    curves: dict[str, list[Curve]] = field(default_factory=dict)  # stage name -> curves
    summary: dict[str, Any] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Human-readable lines: the minima of every curve and the comparisons."""
        out = []
        for stage, curves in self.curves.items():
            for c in curves:
                m = c.minimum
                where = "interior" if m.interior else "at the end of the range"
                out.append(f"{stage}: {c.name}: minimum MSE {m.y:.6g} (PSNR {psnr(m.y):.2f} dB) "
                           f"at {c.x_name} = {m.x:g} ({where})")
        for key, value in self.summary.items():
            if key.startswith("note"):
                out.append(str(value))
        return out


def _kd_stage(capture, result, base: RenderParams, kds, run) -> list[Curve]:
    ptm, ks0 = run([Family(replace(base, mode="ptm")), Family(replace(base, ks=0.0), "kd", tuple(kds))], "kd at ks = 0")
    return [Curve("ptm", "kd", kds, np.full(len(kds), ptm[0])), Curve("erti ks=0", "kd", kds, ks0)]


def run_quality(
    capture_path,
    result_path,
    sweep: str,
    *,
    out_dir: str | Path | None = None,
    alpha: float = 75.0,
    gloss: str = "g2",
    specular: str = "phong",
    ka: float = 0.0,
    ambient: float = 1.0,
    ks: float | None = None,
    kd_grid: tuple[float, float, float] = DEFAULT_KD_GRID,
    ks_grid: tuple[float, float, float] = DEFAULT_KS_GRID,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    lights: Sequence[int] | None = None,
    gloss_classes: Sequence[int] | None = None,
    block_rows: int = 256,
    progress: Callable[[float, str], None] | None = None,
) -> QualityReport:
    """Run the thesis's MSE_eRTI procedure (§5.3) for one swept parameter; optionally write CSV + PNG.

    Parameters
    ----------
    capture_path, result_path : path
        The capture set (the photos O_i) and a result fitted from it.
    sweep : {"kd", "ks", "alpha"}
    out_dir : path, optional
        Folder for ``quality_<stage>.csv``, ``quality_<stage>.png`` and ``quality.json`` (all
        written to a temporary sibling first, then moved in; other files there are kept).
    alpha, gloss, specular, ka, ambient : rendering parameters held fixed (gloss: ``g2`` or ``g3``,
        the model whose ks minimum is searched for).
    ks : float, optional
        For ``sweep="kd"``: the ks of the gloss curves (default: found by the procedure).
    kd_grid, ks_grid : (start, stop, step)
    alphas : sequence of float
        For ``sweep="alpha"``.
    lights : sequence of int, optional
        Capture lights to compare (default all).
    gloss_classes : sequence of int, optional
        Material classes that get gloss (default: the result's ``gloss_classes`` attr; None there
        means every pixel).

    Returns
    -------
    QualityReport
    """
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result

    if sweep not in SWEEPS:
        raise ParameterError(f"--sweep {sweep!r} is not valid; use one of {', '.join(SWEEPS)}")
    if gloss not in ("g2", "g3"):
        raise ParameterError(f"--gloss {gloss!r}: the ks search needs a gloss model, g2 or g3")
    capture = open_capture(capture_path)
    result = open_result(result_path)
    _check_pair(capture, result)
    for name in ("coefficients", "rgb", "normals", "g2", "g3"):
        if name not in result.layers:
            raise ParameterError(f"{result.path}: the result has no {name!r} layer; MSE_eRTI needs it")
    kds, kss = grid(*kd_grid), grid(*ks_grid)
    base = {g: default_params(result, gloss=g, alpha=alpha, specular=specular, ka=ka, ambient=ambient,
                              gloss_classes=gloss_classes) for g in ("g2", "g3")}
    n_passes = {"kd": 2 if ks is not None else 3, "ks": 2, "alpha": 2}[sweep]
    done = [0]

    def run(families, step):
        def sub(fraction, what):
            if progress is not None:
                progress((done[0] + fraction) / n_passes, f"{step}: {what}")
        values = mse_for_families(capture, result, families, lights=lights, block_rows=block_rows, progress=sub)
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

    if sweep in ("ks", "alpha") or ks is None:
        if sweep == "alpha":
            fams = [Family(replace(base[gloss], alpha=float(a), kd=kd_best.x), "ks", tuple(kss)) for a in alphas]
            values = run(fams, f"ks at kd = {kd_best.x:g}")
            curves = [Curve(f"erti {gloss} alpha={a:g}", "ks", kss, values[k]) for k, a in enumerate(alphas)]
            report.curves["alpha"] = curves
            mins = {f"{a:g}": {"ks": c.minimum.x, "mse": c.minimum.y} for a, c in zip(alphas, curves)}
            best_alpha = min(mins, key=lambda a: mins[a]["mse"])
            report.summary.update({"ks_min_by_alpha": mins, "alpha_best": float(best_alpha)})
            report.summary["note_alpha"] = (f"lowest MSE at alpha = {best_alpha} (ks = {mins[best_alpha]['ks']:g}); "
                                            f"kd = {kd_best.x:g} from the ks = 0 search")
        else:
            fams = [Family(replace(base[g], kd=kd_best.x), "ks", tuple(kss)) for g in ("g2", "g3")]
            values = run(fams, f"ks at kd = {kd_best.x:g}")
            curves = [Curve(f"erti {g} kd={kd_best.x:g}", "ks", kss, values[k]) for k, g in enumerate(("g2", "g3"))]
            report.curves["ks"] = curves
            report.summary.update({f"ks_min_{g}": c.minimum.x for g, c in zip(("g2", "g3"), curves)})
            report.summary.update({f"mse_min_{g}": c.minimum.y for g, c in zip(("g2", "g3"), curves)})
            ks_chosen = report.summary[f"ks_min_{gloss}"]
    if sweep == "kd":
        ks_ref = float(ks) if ks is not None else float(ks_chosen)
        fams = [Family(replace(base[g], ks=ks_ref), "kd", tuple(kds)) for g in ("g2", "g3")]
        values = run(fams, f"kd at ks = {ks_ref:g}")
        g2c = Curve(f"erti g2 ks={ks_ref:g}", "kd", kds, values[0])
        g3c = Curve(f"erti g3 ks={ks_ref:g}", "kd", kds, values[1])
        report.curves["kd"] = kd_curves + [g2c, g3c]
        ptm = kd_curves[0].mse
        report.summary.update(_comparison(kds, ptm, kd_curves[1].mse, g2c.mse, g3c.mse, ks_ref))
    if out_dir is not None:
        _write_outputs(report, Path(out_dir))
    return report


def _ranges(x: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    out, start = [], None
    for k, m in enumerate(mask):
        if m and start is None:
            start = k
        if (not m or k == len(mask) - 1) and start is not None:
            end = k if m else k - 1
            out.append([float(x[start]), float(x[end])])
            start = None
    return out


def _fmt_ranges(ranges) -> str:
    return ", ".join(f"[{a:g}, {b:g}]" for a, b in ranges) if ranges else "no part of the grid"


def _comparison(kds, ptm, ks0, g2, g3, ks_ref) -> dict[str, Any]:
    """Where the gloss curves beat the references. Two references: the plain PTM rendering
    ``f_matte RGB`` (constant in kd), and eq. 4.8 without gloss (ks = 0), which is what the thesis's
    figs. 5.4/5.5 plot as "RTI/PTM" against kd (it "does not have a gloss component")."""
    vs_ptm = _ranges(kds, g2 < ptm)
    vs_ks0 = _ranges(kds, g2 < ks0)
    g2_below_g3 = g2 < g3
    note = (f"eRTI G2 (ks = {ks_ref:g}) below plain PTM for kd in {_fmt_ranges(vs_ptm)}; "
            f"below eq. 4.8 without gloss (the thesis's RTI/PTM curve) for kd in {_fmt_ranges(vs_ks0)}; "
            f"G2 below G3 at {int(g2_below_g3.sum())} of {len(kds)} kd values")
    return {"ks_ref": ks_ref, "kd_ranges_g2_below_ptm": vs_ptm, "kd_ranges_g2_below_ks0": vs_ks0,
            "n_kd": int(len(kds)), "n_kd_g2_below_g3": int(g2_below_g3.sum()),
            "n_kd_g2_below_ks0": int((g2 < ks0).sum()), "note_comparison": note}


def _write_outputs(report: QualityReport, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        for stage, curves in report.curves.items():
            x_name = curves[0].x_name
            with open(tmp / f"quality_{stage}.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow([x_name] + [c.name for c in curves])
                for k in range(len(curves[0].x)):
                    w.writerow([f"{curves[0].x[k]:g}"] + [f"{c.mse[k]:.9g}" for c in curves])
            fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
            for c in curves:
                constant = bool(np.all(c.mse == c.mse[0]))
                ax.plot(c.x, c.mse, "--" if constant else "-", label=c.name)
                if not constant:  # mark the minimum of each curve that depends on the swept parameter
                    m = c.minimum
                    ax.plot([m.x], [m.y], "o", color=ax.lines[-1].get_color())
            ax.set_xlabel(x_name)
            ax.set_ylabel("MSE_eRTI (full range = 1)")
            ax.set_title(f"MSE_eRTI against {x_name} ({stage} stage)")
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(tmp / f"quality_{stage}.png")
            plt.close(fig)
        summary = dict(report.summary)
        summary["sweep"] = report.sweep
        summary["minima"] = {f"{stage}/{c.name}": {"x": c.minimum.x, "mse": c.minimum.y, "interior": c.minimum.interior}
                             for stage, curves in report.curves.items() for c in curves}
        (tmp / "quality.json").write_text(json.dumps(summary, indent=1, default=float))
        # every file complete before any is moved; each move is a rename within one filesystem
        out_dir.mkdir(parents=True, exist_ok=True)
        for p in sorted(tmp.iterdir()):
            p.replace(out_dir / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
