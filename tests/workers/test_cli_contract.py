"""The command line's contract, for every ``tessera`` subcommand.

From the project brief: bad input gets a one-line message naming the file, line or parameter and
saying what to do, a non-zero exit, no traceback unless ``--debug``, and nothing half-written at
the output path (nor a temporary sibling beside it); ``--help`` works for each subcommand and
explains its arguments; ``tessera --help`` lists every command with a one-line help.

Most cases run in-process (the ``run_cli`` fixture, fast); a few run the installed console script
in a subprocess, for what only a real process shows: the exit status, the traceback Python prints
under ``--debug``, and anything written straight to the stderr file descriptor (C libraries,
warnings). The inputs are tiny (32 x 32 pixels) and every refusal happens before any real work,
so no benchmark, fit or server is run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer

from pipeline.errors import TesseraError

REPO = Path(__file__).resolve().parents[2]
SIZE = 32  # pixels: the smallest capture the simulator's presets accept comfortably, fast to copy
WIDE = "250"  # COLUMNS for help screens, so that rich does not wrap option names or help lines


# --------------------------------------------------------------------------------------------------
# inputs: one tiny capture set, one tiny result, and malformed variants of them


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """A folder of inputs: a good capture set and result, and one malformed input per kind."""
    from pipeline.fit import fit_stack
    from pipeline.io.capture import open_capture
    from pipeline.io.result import write_result
    from pipeline.simulate import load_scene, render, write_simulation

    root = tmp_path_factory.mktemp("cli-contract")
    cap = write_simulation(render(load_scene("mosaic", {"size": [SIZE, SIZE]})), root / "cap")
    cs = open_capture(cap)
    layers, info = fit_stack(cs.load(), cs.lights, return_info=True)
    opts = info["options"]
    attrs = {"lights": cs.lights.tolist(), "light_positions": None, "basis": opts.basis, "terms": info["terms"],
             "solver": opts.solver, "luminance_scale": float(info["scale"]), "bit_depth": cs.bit_depth,
             "encoding": cs.encoding, "params": opts.to_dict(), "thresholds": list(info["thresholds"]),
             "gloss_classes": None, "flag_bits": info["flag_bits"], "condition": info["condition"],
             "source": str(cap), "normals_method": info["normals_method"]}
    write_result(root / "res.zarr", layers, attrs)
    shutil.rmtree(shutil.copytree(root / "res.zarr", root / "no-coef.zarr") / "coefficients")  # a damaged result
    import zarr

    zarr.open_group(root / "plain.zarr", mode="w").attrs["note"] = "a zarr group, not a tessera result"

    def variant(name: str) -> Path:
        return Path(shutil.copytree(cap, root / name, ignore=shutil.ignore_patterns("truth")))

    lp = variant("bad-lp") / "lights.lp"  # row 3 (the second image) has a word for a number
    rows = lp.read_text().splitlines()
    rows[2] = rows[2].split()[0] + " abc 0 1"
    lp.write_text("\n".join(rows) + "\n")
    (variant("bad-json") / "capture.json").write_text('{"source": \n')
    (variant("missing-image") / "image005.tif").unlink()
    trunc = variant("truncated-image") / "image003.tif"
    trunc.write_bytes(trunc.read_bytes()[:100])
    # a .lp naming an image outside its folder: a capture set is one folder (docs/ARCHITECTURE.md)
    outside = variant("outside-image")
    (outside / "image002.tif").unlink()
    rows = (outside / "lights.lp").read_text().splitlines()
    rows[2] = "../cap/image002.tif " + " ".join(rows[2].split()[1:])
    (outside / "lights.lp").write_text("\n".join(rows) + "\n")

    (root / "bad.toml").write_text("size = [32\n")
    (root / "bad.json").write_text("{\n")
    (root / "camp-bad").mkdir()
    (root / "camp-bad" / "campaign.json").write_text('{"name": \n')
    (root / "camp-no-tile").mkdir()
    (root / "camp-no-tile" / "campaign.json").write_text(json.dumps({"name": "c", "tiles": [{"name": "t0", "path": "t0"}]}))
    camp = root / "camp"
    camp.mkdir()
    shutil.copytree(cap, camp / "t0", ignore=shutil.ignore_patterns("truth"))
    (camp / "campaign.json").write_text(json.dumps({"name": "c", "tiles": [{"name": "t0", "path": "t0"}]}))
    return root


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under ``folder`` with its size and modification time."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = p.stat()
        out[str(p.relative_to(folder))] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return out


def check_error_output(err: str) -> str:
    """Assert that stderr is a tessera error or a click usage error; return which ('tessera' or 'usage')."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "a refused input must say why on stderr"
    if lines[0].startswith("Usage: tessera"):
        # click's usage error: Usage line, a "Try 'tessera ... --help'" hint, then "Error: ..."
        assert all(ln.startswith(("Usage: tessera", "Try 'tessera", "Error: ")) for ln in lines), err
        assert sum(ln.startswith("Error: ") for ln in lines) == 1, err
        return "usage"
    bad = [ln for ln in lines if not ln.startswith("tessera: error: ")]
    assert not bad, f"stderr lines not starting with 'tessera: error: ': {bad}"
    # an unexpected exception is caught as a last resort with this hint; bad input must be a TesseraError
    assert "(run with --debug for the traceback)" not in err, f"not a TesseraError: {err}"
    return "tessera"


# --------------------------------------------------------------------------------------------------
# bad input, every command


@dataclass(frozen=True)
class Case:
    """A refused command line: ``args`` (``{name}`` = a path in ``inputs``), what stderr must name,
    the output path that must not appear (relative to the working folder), a folder that exists
    beforehand and must survive untouched."""

    id: str
    args: tuple[str, ...]
    names: tuple[str, ...]
    out: str | None = None
    existing: str | None = None


def C(id_, args, names, out=None, existing=None):  # noqa: N802 - short table rows
    return Case(id_, tuple(args.split()) if isinstance(args, str) else tuple(args),
                (names,) if isinstance(names, str) else tuple(names), out, existing)


CASES = [
    # simulate (SIM)
    C("simulate-unknown-scene", "simulate --scene nosuch --out o", "nosuch", "o"),
    C("simulate-negative-size", "simulate --set size=[-5,32] --out o", "size", "o"),
    C("simulate-set-not-key-value", "simulate --set size --out o", "--set", "o"),
    C("simulate-no-out", "simulate --set size=[32,32]", "--out"),
    C("simulate-bad-toml", "simulate --scene {bad.toml} --out o", "bad.toml", "o"),
    C("simulate-seed-not-int", "simulate --seed abc --out o", "--seed", "o"),
    C("simulate-out-exists", "simulate --set size=[32,32] --out existing", "existing", existing="existing"),
    # --overwrite never replaces the folder one works in (nor, through 'x/..', a folder holding it)
    C("simulate-overwrite-cwd", "simulate --set size=[32,32] --out . --overwrite", "current folder", existing="x"),
    C("simulate-overwrite-parent", "simulate --set size=[32,32] --out existing/.. --overwrite", "current folder",
      existing="existing"),
    # check (lead)
    C("check-no-folder", "check nosuch", "nosuch"),
    C("check-bad-lp", "check {bad-lp}", "lights.lp:3"),
    C("check-bad-capture-json", "check {bad-json}", "capture.json:2"),
    C("check-missing-image", "check {missing-image}", ("lights.lp:6", "image005.tif")),
    C("check-truncated-image", "check {truncated-image}", "image003.tif"),
    C("check-image-outside-folder", "check {outside-image}", ("lights.lp:3", "image002.tif")),
    C("check-file-not-folder", "check {cap}/lights.lp", "lights.lp"),
    C("check-no-argument", "check", "capture"),
    # lights (CALIB)
    C("lights-no-folder", "lights nosuch --out l.lp", "nosuch", "l.lp"),
    C("lights-no-sphere-found", "lights {cap} --out l.lp", "--sphere", "l.lp"),
    C("lights-count-zero", "lights {cap} --out l.lp --count 0", "--count", "l.lp"),
    C("lights-sphere-not-numbers", "lights {cap} --out l.lp --sphere abc", "--sphere", "l.lp"),
    C("lights-lens-missing", "lights {cap} --out l.lp --lens nosuch.json", ("--lens", "nosuch.json"), "l.lp"),
    C("lights-two-folders", "lights {cap} {cap} --out l.lp", "capture folder", "l.lp"),
    # a negative radius is a value of --sphere, not an unknown option '-3'
    C("lights-sphere-negative-radius", "lights {cap} --out l.lp --sphere 1 2 -3", ("--sphere", "radius R must be > 0"),
      "l.lp"),
    C("lights-unknown-option", "lights {cap} --out l.lp --foo", ("--foo", "no such option"), "l.lp"),
    C("lights-no-out", "lights {cap}", "--out"),
    C("lights-bad-method", "lights {cap} --out l.lp --method nosuch", ("--method nosuch", "auto, mirror, falloff"), "l.lp"),
    C("lights-max-uncertainty-zero", "lights {cap} --out l.lp --max-uncertainty 0",
      ("--max-uncertainty 0", "positive number of degrees"), "l.lp"),
    # calibrate (CALIB)
    C("calibrate-dome-no-folder", "calibrate dome nosuch --out d.json", "nosuch", "d.json"),
    C("calibrate-dome-region-outside", "calibrate dome {cap} --out d.json --region 0 0 500 500",
      ("image001.tif: region=[0, 0, 500, 500] is not inside the 32x32 image",), "d.json"),  # said once, not twice
    C("calibrate-apply-dome-missing", "calibrate apply {cap} --dome nosuch.json", "nosuch.json"),
    C("calibrate-apply-dome-not-json", "calibrate apply {cap} --dome {bad.json}", "bad.json"),
    C("calibrate-white-no-region", "calibrate white {cap}", "--region"),
    C("calibrate-white-region-empty", "calibrate white {cap} --region 0 0 0 0", "region"),
    C("calibrate-exposure-negative-threshold", "calibrate exposure {cap} --threshold -1", "--threshold"),
    C("calibrate-exposure-bad-lp", "calibrate exposure {bad-lp}", "lights.lp:3"),
    # fit (CHUNK / FIT)
    C("fit-no-folder", "fit nosuch --out r.zarr", "nosuch", "r.zarr"),
    C("fit-bad-lp", "fit {bad-lp} --out r.zarr", "lights.lp:3", "r.zarr"),
    C("fit-bad-capture-json", "fit {bad-json} --out r.zarr", "capture.json", "r.zarr"),
    # FitOptions' messages name the flags of `tessera fit`, not its field names (n_classes, ...)
    C("fit-solver", "fit {cap} --out r.zarr --solver foo", ("--solver 'foo'",), "r.zarr"),
    C("fit-basis", "fit {cap} --out r.zarr --basis foo", ("--basis 'foo'",), "r.zarr"),
    C("fit-negative-chunk", "fit {cap} --out r.zarr --chunk -5", "--chunk", "r.zarr"),
    C("fit-chunk-not-int", "fit {cap} --out r.zarr --chunk abc", "--chunk", "r.zarr"),
    C("fit-dtype", "fit {cap} --out r.zarr --dtype float16", "--dtype 'float16'", "r.zarr"),
    C("fit-thresholds", "fit {cap} --out r.zarr --thresholds abc", "--thresholds", "r.zarr"),
    C("fit-classes-zero", "fit {cap} --out r.zarr --classes 0", "--classes 0", "r.zarr"),
    C("fit-normals", "fit {cap} --out r.zarr --normals foo", "--normals 'foo'", "r.zarr"),
    C("fit-demosaic", "fit {cap} --out r.zarr --demosaic foo", ("--demosaic 'foo'", "bilinear, ea, vng, menon, ahd"), "r.zarr"),
    C("ingest-demosaic", "ingest {cap} -o s.zarr --demosaic foo", ("--demosaic 'foo'", "bilinear, ea, vng, menon, ahd"),
      "s.zarr"),
    C("fit-gamma", "fit {cap} --out r.zarr --gamma -1", "--gamma -1", "r.zarr"),
    C("fit-thresholds-outside", "fit {cap} --out r.zarr --classes 2 --thresholds 2", ("--thresholds", "outside (0, 1)"),
      "r.zarr"),
    C("fit-thresholds-negative", "fit {cap} --out r.zarr --thresholds=-0.1,0.5", ("--thresholds", "outside (0, 1)"),
      "r.zarr"),
    C("fit-classes-and-thresholds-disagree", "fit {cap} --out r.zarr --classes 3 --thresholds 0.3",
      ("--classes 3", "--thresholds [0.3]", "disagree", "make 2 classes"), "r.zarr"),
    C("fit-out-exists", "fit {cap} --out existing", "existing", existing="existing"),
    C("fit-no-out", "fit {cap}", "--out"),
    # --overwrite never deletes an input, nor the current folder (nor, through 'x/..', a folder holding one)
    C("fit-overwrite-the-input", "fit {cap} --out {cap} --overwrite", ("--out", "the input")),
    C("fit-overwrite-inputs-parent", "fit {cap} --out {cap}/.. --overwrite", ("--out", "the input")),
    C("fit-overwrite-cwd", "fit {cap} --out=. --overwrite", ("--out", "current folder"), existing="x"),
    C("ingest-overwrite-inputs-parent", "ingest {cap} -o {cap}/.. --overwrite", ("--out", "the input")),
    C("export-overwrite-the-input", "export {res.zarr} --format tiff16 --out {res.zarr} --overwrite",
      ("--out", "the input")),
    C("export-overwrite-inputs-parent", "export {res.zarr} --format iiif --out {res.zarr}/.. --overwrite",
      ("--out", "the input")),
    C("stitch-overwrite-inputs-parent", "stitch {res.zarr} {res.zarr} --out {res.zarr}/.. --overwrite",
      ("--out", "the input")),
    C("run-overwrite-the-campaign", "run {camp} --out {camp} --overwrite", ("--out", "the input")),
    # relight (RENDER)
    C("relight-not-a-result", "relight {cap} --light 0 0 1 --out o.tif", "cap", "o.tif"),
    C("relight-no-result", "relight nosuch --light 0 0 1 --out o.tif", "nosuch", "o.tif"),
    C("relight-no-light", "relight {res.zarr} --out o.tif", "--light", "o.tif"),
    C("relight-zarr-not-a-result", "relight {plain.zarr} --light 0 0 1 --out o.tif", "plain.zarr", "o.tif"),
    C("relight-result-without-coefficients", "relight {no-coef.zarr} --light 0 0 1 --out o.tif",
      ("no-coef.zarr", "coefficients"), "o.tif"),
    C("relight-zero-light", "relight {res.zarr} --light 0 0 0 --out o.tif", "light", "o.tif"),
    C("relight-light-below", "relight {res.zarr} --light 0.1 0.2 -0.5 --out o.tif", "lw", "o.tif"),
    C("relight-bad-format", "relight {res.zarr} --light 0 0 1 --out o.bmp", ("--out", ".bmp"), "o.bmp"),
    C("relight-16bit-as-jpeg", "relight {res.zarr} --light 0 0 1 --out o.jpg", "16-bit", "o.jpg"),
    C("relight-render", "relight {res.zarr} --light 0 0 1 --out o.tif --render foo", "foo", "o.tif"),
    C("relight-gloss", "relight {res.zarr} --light 0 0 1 --out o.tif --gloss foo", "gloss", "o.tif"),
    C("relight-specular", "relight {res.zarr} --light 0 0 1 --out o.tif --specular foo", "specular", "o.tif"),
    C("relight-alpha", "relight {res.zarr} --light 0 0 1 --out o.tif --alpha -5", "alpha", "o.tif"),
    C("relight-block-rows", "relight {res.zarr} --light 0 0 1 --out o.tif --block-rows -1", "--block-rows", "o.tif"),
    C("relight-gloss-classes", "relight {res.zarr} --light 0 0 1 --out o.tif --gloss-classes a", "--gloss-classes",
      "o.tif"),
    C("relight-out-folder-missing", "relight {res.zarr} --light 0 0 1 --out nodir/o.tif", "nodir", "nodir"),
    C("relight-out-folder-is-a-file", "relight {res.zarr} --light 0 0 1 --out {bad.json}/o.tif", "bad.json"),
    C("relight-out-is-a-folder", "relight {res.zarr} --light 0 0 1 --out d.tif", ("--out", "folder"), existing="d.tif"),
    C("relight-render", "relight {res.zarr} --light 0 0 1 --out o.tif --render foo", ("--render 'foo'", "ptm, erti"),
      "o.tif"),
    # an existing image is replaced only with --overwrite (the snapshot of the inputs shows it untouched)
    C("relight-out-exists", "relight {res.zarr} --light 0 0 1 --out {cap}/image001.tif",
      ("image001.tif", "exists", "--overwrite")),
    # quality (RENDER)
    C("quality-out-is-a-file", "quality {cap} {res.zarr} --out {bad.json}", ("--out", "bad.json")),
    C("quality-lights-none", "quality {cap} {res.zarr} --lights 5:2 --out q", ("--lights", "no light"), "q"),
    C("quality-no-capture", "quality nosuch {res.zarr} --out q", "nosuch", "q"),
    C("quality-not-a-result", "quality {cap} {cap} --out q", "cap", "q"),
    C("quality-bad-lp", "quality {bad-lp} {res.zarr} --out q", "lights.lp:3", "q"),
    C("quality-result-without-coefficients", "quality {cap} {no-coef.zarr} --out q", ("no-coef.zarr", "coefficients"),
      "q"),
    C("quality-sweep", "quality {cap} {res.zarr} --sweep foo --out q", "--sweep", "q"),
    C("quality-kd-grid", "quality {cap} {res.zarr} --kd-grid abc --out q", "--kd-grid", "q"),
    C("quality-ks-grid-empty", "quality {cap} {res.zarr} --ks-grid 1:0:0.1 --out q", "--ks-grid", "q"),
    C("quality-lights-outside", "quality {cap} {res.zarr} --lights 99 --out q", "--lights", "q"),
    C("quality-alphas", "quality {cap} {res.zarr} --alphas x --out q", "--alphas", "q"),
    C("quality-block-rows", "quality {cap} {res.zarr} --block-rows 0 --out q", "--block-rows", "q"),
    C("quality-gloss", "quality {cap} {res.zarr} --gloss foo --out q", "--gloss", "q"),
    # ingest (CHUNK)
    C("ingest-no-folder", "ingest nosuch --out i.zarr", "nosuch", "i.zarr"),
    C("ingest-bad-capture-json", "ingest {bad-json} --out i.zarr", "capture.json", "i.zarr"),
    C("ingest-truncated-image", "ingest {truncated-image} --out i.zarr", "image003.tif", "i.zarr"),
    C("ingest-codec", "ingest {cap} --out i.zarr --codec foo", "--codec", "i.zarr"),
    C("ingest-negative-chunk", "ingest {cap} --out i.zarr --chunk -1", "--chunk", "i.zarr"),
    C("ingest-out-exists", "ingest {cap} --out existing", "existing", existing="existing"),
    # export (EXPORT)
    *[C(f"export-{f}-not-a-result", f"export {{cap}} --format {f} --out e", "cap", "e")
      for f in ("iiif", "relight", "ptm", "tiff16")],
    *[C(f"export-{f}-result-without-coefficients", f"export {{no-coef.zarr}} --format {f} --out e",
        ("no-coef.zarr", "coefficients"), "e") for f in ("iiif", "relight", "ptm", "tiff16")],
    C("export-zarr-not-a-result", "export {plain.zarr} --format iiif --out e", "plain.zarr", "e"),
    C("export-no-result", "export nosuch --format iiif --out e", "nosuch", "e"),
    C("export-format", "export {res.zarr} --format foo --out e", "--format", "e"),
    C("view-not-an-export", "view {res.zarr}", ("res.zarr", "manifest.json")),
    C("view-port", "view {res.zarr} --port 70000", "--port"),
    C("export-quality", "export {res.zarr} --format iiif --out e --quality 0", "--quality", "e"),
    C("export-tile-size", "export {res.zarr} --format iiif --out e --tile-size 0", "--tile-size 0", "e"),
    C("export-image-format", "export {res.zarr} --format relight --out e --image-format bmp", "bmp", "e"),
    C("export-out-exists", "export {res.zarr} --format iiif --out existing", "existing", existing="existing"),
    # stitch, run, demo (STITCH)
    C("stitch-no-result", "stitch {res.zarr} nosuch --out s.zarr", "nosuch", "s.zarr"),
    C("stitch-not-a-result", "stitch {res.zarr} {cap} --out s.zarr", "cap", "s.zarr"),
    C("stitch-negative-chunk", "stitch {res.zarr} {res.zarr} --out s.zarr --chunk -1", "chunk", "s.zarr"),
    C("stitch-min-overlap", "stitch {res.zarr} {res.zarr} --out s.zarr --min-overlap -3", "--min-overlap -3",
      "s.zarr"),
    C("stitch-campaign-missing", "stitch {res.zarr} {res.zarr} --out s.zarr --campaign nosuch", "nosuch", "s.zarr"),
    C("run-no-campaign", "run nosuch --out m.zarr", "nosuch", "m.zarr"),
    C("run-bad-campaign-json", "run {camp-bad} --out m.zarr", "campaign.json:2", "m.zarr"),
    C("run-tile-missing", "run {camp-no-tile} --out m.zarr", ("campaign.json", "t0"), "m.zarr"),
    C("run-solver", "run {camp} --out m.zarr --solver foo", "solver", "m.zarr"),
    C("run-demosaic", "run {camp} --out m.zarr --demosaic foo", ("--demosaic 'foo'", "bilinear, ea, vng, menon, ahd"),
      "m.zarr"),
    C("run-basis", "run {camp} --out m.zarr --basis foo", "basis", "m.zarr"),
    C("demo-out-not-a-demo", "demo --out existing", "existing", existing="existing"),
    # serve (API): refused before the server starts
    C("serve-port-zero", "serve --port 0", "--port"),
    C("serve-port-too-big", "serve --port 99999", "--port"),
    C("serve-cluster-workers", "serve --cluster-workers 0", "--cluster-workers"),
    C("serve-database-url-no-dialect", "serve --database-url foo://", ("--database-url", "foo://")),
    C("serve-database-url-unparsable", "serve --database-url nonsense", "--database-url nonsense"),
    C("serve-database-url-cannot-connect", "serve --database-url sqlite:////nonexistent-folder/x.db",
      ("--database-url", "cannot connect")),
    C("serve-log-level", "serve --log-level foo", ("--log-level", "critical, error, warning, info, debug")),
    C("serve-data-dir-is-a-file", "serve --data-dir {bad.json}", ("--data-dir", "bad.json", "not a folder")),
    # bench: only option values refused before anything runs
    C("bench-unknown", "bench nosuch", "nosuch"),
    C("bench-scale-lights", "bench scale --lights abc --no-write", "--lights"),
    C("bench-accuracy-size", "bench accuracy --size abc --no-write", "--size"),
    # refused before the --out folder is made
    C("bench-accuracy-size-negative", "bench accuracy --size -5 --out b --no-write", "--size", "b"),
    C("bench-accuracy-repeats-zero", "bench accuracy --repeats 0 --out b --no-write", "--repeats", "b"),
    C("bench-lights-seeds", "bench lights --seeds 0 --no-write", "--seeds"),
    C("bench-stitch-grids", "bench stitch --grids foo --no-write", "--grids"),
    C("bench-viewer-moves", "bench viewer --moves abc --no-write", "--moves"),
    C("bench-viewer-moves-zero", "bench viewer --moves 0 --no-write", "--moves"),
    C("bench-viewer-repeats-zero", "bench viewer --repeats 0 --no-write", "--repeats"),
    C("bench-api-clients", "bench api --clients 0 --no-write", "--clients"),
    # acquire (ACQUIRE): refused before any device is opened or --out is made
    C("acquire-dome-no-dome", "acquire dome --out s", "--dome", "s"),
    C("acquire-dome-missing-file", "acquire dome --dome nosuch.toml --out s", "nosuch.toml", "s"),
    C("acquire-dome-not-toml", "acquire dome --dome {bad.json} --out s", "bad.json", "s"),
    C("acquire-dome-camera", "acquire dome --dome d.toml --camera foo --out s", "--camera", "s"),
    C("acquire-dome-retakes", "acquire dome --dome d.toml --retakes -1 --out s", "--retakes", "s"),
    C("acquire-dome-upload-url", "acquire dome --dome d.toml --out s --upload ftp://x", "--upload", "s"),
    C("acquire-dome-fault", "acquire dome --simulate mosaic --dome d.toml --out s --simulate-fault foo",
      "--simulate-fault", "s"),
    C("acquire-watch-no-folder", "acquire watch nosuch --out s", "nosuch", "s"),
    C("acquire-watch-basis", "acquire watch {cap} --out s --basis foo", "--basis 'foo'", "s"),
    C("acquire-watch-sphere", "acquire watch {cap} --out s --sphere 1,2", "--sphere", "s"),
    C("acquire-watch-max-gap", "acquire watch {cap} --out s --max-gap 400", "--max-gap", "s"),
    C("acquire-watch-out-not-a-session", "acquire watch {cap} --out existing", ("existing", "not an acquisition"),
      existing="existing"),
    C("unknown-command", "nosuch", "nosuch"),
]


def _args(case: Case, inputs: Path) -> list[str]:
    out = []
    for a in case.args:
        if a.startswith("{") and "}" in a:
            key, rest = a[1:].split("}", 1)
            a = str(inputs / key) + rest
        out.append(a)
    return out


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_refused_cleanly(case, inputs, tmp_path, monkeypatch, run_cli, capsys):
    """Non-zero exit, one-line error(s) naming the file or parameter, no traceback, nothing left
    behind; with ``--debug`` the exception itself comes out (the console script prints its traceback)."""
    from workers.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TESSERA_DOMES_DIR", str(tmp_path / "domes"))  # never the user's dome store
    if case.existing:
        (tmp_path / case.existing).mkdir()
        (tmp_path / case.existing / "keep.txt").write_text("not tessera's")
    before_inputs, before_here = _snapshot(inputs), _snapshot(tmp_path)
    args = _args(case, inputs)

    code, out, err = run_cli(*args)
    assert code != 0, f"accepted: tessera {' '.join(case.args)}\n{out}"
    kind = check_error_output(err)
    for name in case.names:
        assert name in err, f"the message does not name {name!r}: {err}"
    if case.out:
        assert not (tmp_path / case.out).exists(), f"{case.out} left behind after a refused input"
    assert _snapshot(tmp_path) == before_here, "files left in the output's folder (a temporary sibling?)"
    assert _snapshot(inputs) == before_inputs, "a refused command changed its inputs"

    # --debug (before or after the subcommand) lets the error through, for its traceback
    for debug_args in (["--debug", *args], [*args, "--debug"]):
        if kind == "usage":  # usage errors are not bugs: shown the same way with --debug
            assert main(debug_args) == code
            assert "Error: " in capsys.readouterr().err
        else:
            with pytest.raises(TesseraError) as info:
                main(debug_args)
            assert info.value.exit_code == code
            for name in case.names:
                assert name in str(info.value)
        assert _snapshot(tmp_path) == before_here


# --------------------------------------------------------------------------------------------------
# the real console script


def _tessera() -> list[str]:
    """The installed console script (``tessera = workers.entry:run`` in pyproject.toml)."""
    script = Path(sys.executable).with_name("tessera")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", "workers.cli"]


def _run(args, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "120"}
    return subprocess.run([*_tessera(), *map(str, args)], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


# one refusal per kind of error, through the real script: a TesseraError (exit 2), a usage error
# (exit 2), several problems in one input; and an option whose value is only checked by a library
SUBPROCESS = [
    ("check", "{bad-lp}", "lights.lp:3"),
    ("fit", "{cap}", "--out", "r.zarr", "--chunk", "abc", "--chunk"),
    ("relight", "{res.zarr}", "--light", "0", "0", "1", "--out", "o.tif", "--block-rows", "-1", "--block-rows"),
    ("export", "{res.zarr}", "--format", "iiif", "--out", "e", "--quality", "0", "--quality"),
    ("simulate", "--scene", "{bad.toml}", "--out", "o", "bad.toml"),
]


@pytest.mark.parametrize("row", SUBPROCESS, ids=[r[0] for r in SUBPROCESS])
def test_console_script_refuses_with_one_line(row, inputs, tmp_path):
    *args, name = row
    args = [str(inputs / a[1:-1]) if a.startswith("{") else a for a in args]
    proc = _run(args, tmp_path)
    assert proc.returncode == 2, proc.stderr  # TesseraError.exit_code and click's usage-error code
    check_error_output(proc.stderr)
    assert name in proc.stderr
    assert proc.stdout == ""
    assert list(tmp_path.iterdir()) == [], "left behind after a refused input"


def test_console_script_debug_shows_the_traceback(inputs, tmp_path):
    for args in (["--debug", "check", inputs / "bad-lp"], ["check", inputs / "bad-lp", "--debug"]):
        proc = _run(args, tmp_path)
        assert proc.returncode != 0
        assert "Traceback (most recent call last)" in proc.stderr
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("pipeline.errors.CaptureError: ") and "lights.lp:3" in last, last
    proc = _run(["check", inputs / "bad-lp"], tmp_path)
    assert "Traceback" not in proc.stderr and proc.returncode == 2


def test_console_script_lists_every_problem_of_an_input(inputs, tmp_path):
    """A capture set with two problems: each on its own line, each naming its file (and line)."""
    bad = Path(shutil.copytree(inputs / "bad-lp", tmp_path / "two"))
    (bad / "capture.json").write_text('{"encoding": "foo"}')
    proc = _run(["check", bad], tmp_path)
    assert proc.returncode == 2
    check_error_output(proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 2, proc.stderr
    assert any("lights.lp:3" in ln for ln in lines) and any("capture.json" in ln and "encoding" in ln for ln in lines)


# --------------------------------------------------------------------------------------------------
# --help


def _commands():
    """(path, click command) for every leaf command of the app, groups included as their own entry."""
    from workers.cli import app

    root = typer.main.get_command(app)
    out = []

    def walk(cmd, path):
        out.append((path, cmd))
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, (*path, name))

    walk(root, ())
    return out


COMMANDS = _commands()


@pytest.mark.parametrize("path,cmd", COMMANDS, ids=[" ".join(p) or "tessera" for p, _ in COMMANDS])
def test_help_explains_every_argument(path, cmd, run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", WIDE)
    code, out, err = run_cli(*path, "--help")
    assert code == 0, err
    assert f"Usage: tessera {' '.join(path)}".rstrip() in " ".join(out.split()), out[:300]
    assert cmd.help and cmd.help.strip(), f"tessera {' '.join(path)} has no help text"
    first = cmd.help.strip().split("\n\n")[0]
    assert "\n" not in first.strip(), f"the first paragraph of the help is not one line: {first!r}"
    assert first.strip() in out
    for param in cmd.params:
        if param.name == "help":
            continue
        assert param.help and param.help.strip(), f"{' '.join(path)}: {param.name} has no help"
        if isinstance(param, typer.core.TyperArgument) or getattr(param, "param_type_name", "") == "argument":
            shown = (param.metavar or param.name).lower()  # a metavar replaces the name
            assert shown in out.lower(), f"argument {shown} not in the help"
        else:
            longest = max(param.opts, key=len)
            assert longest in out, f"option {longest} not in the help of tessera {' '.join(path)}"
        assert " ".join(param.help.split()[:4]) in " ".join(out.split()), f"{param.name}'s help not shown"
    for name, sub in getattr(cmd, "commands", {}).items():
        assert name in out
        assert sub.help.strip().split("\n\n")[0].strip() in out, f"{name}: no one-line help in the list"


def test_every_command_module_is_registered():
    """Each workers/cli/<name>.py (and workers/bench/<name>.py) is reachable from `tessera`."""
    from workers.cli import COMMANDS as NAMES
    from workers.cli.bench import BENCHMARKS

    # options.py declares the flags from the option models; it is no command
    modules = {p.stem for p in (REPO / "workers" / "cli").glob("*.py")} - {"__init__", "__main__", "options"}
    assert modules == set(NAMES)
    top = {p[0] for p, _ in COMMANDS if len(p) == 1}
    assert top == set(NAMES)
    benches = {p[1] for p, _ in COMMANDS if len(p) == 2 and p[0] == "bench"}
    assert benches == {name.replace("_", "-") for name in BENCHMARKS}
    bench_modules = {p.stem for p in (REPO / "workers" / "bench").glob("*.py")} - {"__init__", "common"}
    assert set(BENCHMARKS) <= bench_modules


def test_simulate_list_and_no_out(run_cli, tmp_path, monkeypatch):
    """`simulate --list` needs no --out and prints every preset (one a line); nothing written."""
    from pipeline.simulate import list_presets

    monkeypatch.chdir(tmp_path)
    code, out, _ = run_cli("simulate", "--list")
    assert code == 0 and out.split() == list(list_presets())
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# progress: a bar on long work when stderr is a terminal, nothing on stderr otherwise


def _run_on_terminal(args, cwd: Path) -> tuple[int, str, str]:
    """Run the console script with stderr on a pseudo-terminal; returns (code, stdout, terminal text)."""
    import pty

    master, slave = pty.openpty()
    env = {**os.environ, "COLUMNS": "100", "TERM": "xterm"}
    proc = subprocess.Popen([*_tessera(), *map(str, args)], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:  # drain the terminal until the child closes it (EIO on Linux)
        try:
            chunk = os.read(master, 65536)
        except OSError:
            break
        if not chunk:
            break
        chunks.append(chunk)
    out = proc.stdout.read().decode()
    proc.wait(timeout=120)
    proc.stdout.close()
    os.close(master)
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


PROGRESS = [  # quick runs of commands that report progress
    ("quality", ["quality", "{cap}", "{res.zarr}", "--kd-grid", "0:1:0.5", "--ks-grid", "0:1:0.5"]),
    ("ingest", ["ingest", "{cap}", "--out", "i.zarr"]),
]


@pytest.mark.parametrize("name,args", PROGRESS, ids=[p[0] for p in PROGRESS])
def test_progress_bar_only_on_a_terminal(name, args, inputs, tmp_path):
    args = [str(inputs / a[1:-1]) if a.startswith("{") else a for a in args]
    (tmp_path / "tty").mkdir()
    (tmp_path / "pipe").mkdir()
    code, out, term = _run_on_terminal(args, tmp_path / "tty")
    assert code == 0, term
    assert name in term and "100.0%" in term, f"no progress bar on the terminal: {term[-300:]!r}"
    proc = _run(args, tmp_path / "pipe")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", f"stderr is not a terminal, yet: {proc.stderr[:300]!r}"
    assert proc.stdout.strip() == out.strip().replace(str(tmp_path / "tty"), str(tmp_path / "pipe"))


# --------------------------------------------------------------------------------------------------
# an interrupted write leaves nothing behind


def _interrupt_after_partial_write(*args, **kwargs):
    """Stand-in for a writer: write a few bytes where asked (a path argument), then be interrupted."""
    target = next((a for a in (*args, *kwargs.values()) if isinstance(a, (str, Path))), None)
    if target is not None and Path(target).parent.exists() and not Path(target).is_dir():
        Path(target).write_bytes(b"partial")
    raise KeyboardInterrupt


INTERRUPTED = [  # (id, command line, the writer interrupted, output)
    ("simulate", "simulate --set size=[32,32] --out o", "pipeline.simulate.writer._write_truth", "o"),
    ("relight-tif", "relight {res.zarr} --light 0 0 1 --out o.tif", "tifffile.imwrite", "o.tif"),
    ("relight-png", "relight {res.zarr} --light 0 0 1 --out o.png", "cv2.imwrite", "o.png"),
    ("quality", "quality {cap} {res.zarr} --kd-grid 0:1:0.5 --ks-grid 0:1:0.5 --out q",
     "matplotlib.figure.Figure.savefig", "q"),
]


@pytest.mark.parametrize("id_,args,writer,out", INTERRUPTED, ids=[i[0] for i in INTERRUPTED])
def test_interrupted_write_leaves_nothing(id_, args, writer, out, inputs, tmp_path, monkeypatch, run_cli):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(writer, _interrupt_after_partial_write)
    code, _, err = run_cli(*_args(C(id_, args, ()), inputs))
    assert code == 130 and err.strip() == "tessera: error: interrupted", err
    assert list(tmp_path.iterdir()) == [], f"left behind: {[p.name for p in tmp_path.iterdir()]}"


def test_out_through_dot_dot_replaces_the_folder_it_names(tmp_path, monkeypatch, run_cli):
    """``--out d/sub/.. --overwrite`` replaces ``d`` (what it names) and leaves no temporary sibling;
    the writers' temporary folder used to be made inside ``d`` and deleted with it, then the rename failed."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d" / "sub").mkdir(parents=True)
    code, out, err = run_cli("simulate", "--set", "size=[32,32]", "--out", "d/sub/..", "--overwrite")
    assert code == 0, err
    assert (tmp_path / "d" / "lights.lp").is_file() and not (tmp_path / "d" / "sub").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_python_m_workers_cli_is_the_console_script(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "workers.cli", "check", "nosuch"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 2
    assert proc.stderr.startswith("tessera: error: nosuch: ") and proc.stderr.count("\n") == 1, proc.stderr


def test_library_warnings_are_one_line(inputs, tmp_path, monkeypatch, run_cli):
    """A ``warnings.warn`` from the library reaches the user as one ``tessera: warning:`` line
    (Python's default shows the file, line number and source line: two lines of noise)."""
    import warnings

    import workers.cli.check as check_cli
    from pipeline.io.capture import open_capture

    def warning_open(*args, **kwargs):
        warnings.warn("thresholds from quantiles (a test warning)", UserWarning, stacklevel=2)
        return open_capture(*args, **kwargs)

    monkeypatch.setattr(check_cli, "open_capture", warning_open)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # restored after the test
    code, out, err = run_cli("check", inputs / "cap")
    assert code == 0
    assert err == "tessera: warning: thresholds from quantiles (a test warning)\n"


# --------------------------------------------------------------------------------------------------
# the exporters' atomic output folder, called directly (the service calls it without the CLI's checks)


def test_atomic_dir_resolves_dot_dot_and_never_replaces_a_folder_holding_the_work(inputs, tmp_path, monkeypatch):
    """``keep/x/..`` names ``keep``: replaced whole, its temporary folder beside it (it used to be made
    inside ``keep``, deleted with it, and the rename crashed); a folder holding the current folder or
    a protected input is refused even with ``overwrite``."""
    from pipeline.errors import ParameterError
    from pipeline.io.atomic import atomic_dir, atomic_file
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result

    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep" / "x").mkdir(parents=True)
    (tmp_path / "keep" / "old.txt").write_text("old")
    with atomic_dir("keep/x/..", overwrite=True) as tmp:
        assert tmp.parent == tmp_path  # beside keep, not inside it
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep"]
    assert sorted(p.name for p in (tmp_path / "keep").iterdir()) == ["new.txt"]

    (tmp_path / "keep" / "here").mkdir()
    monkeypatch.chdir(tmp_path / "keep" / "here")
    for out in (tmp_path / "keep", "..", "."):
        with pytest.raises(ParameterError, match=r"is or holds the current folder, which overwrite=True would delete"):
            with atomic_dir(out, overwrite=True):
                pass
    with pytest.raises(ParameterError, match=r"output \.\.: exists; choose a new output path or pass overwrite=True"):
        with atomic_dir("..", overwrite=False):
            pass
    with pytest.raises(ParameterError, match=r"is or holds the input .*res\.zarr"):
        with atomic_file(inputs, overwrite=True, protect=[inputs / "res.zarr"]):
            pass
    assert (tmp_path / "keep" / "new.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep"]

    # the IIIF exporter protects its input result: replacing the folder that holds it is refused
    copy = Path(shutil.copytree(inputs / "res.zarr", tmp_path / "keep" / "res.zarr"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ParameterError, match=r"is or holds the input .*res\.zarr"):
        export_iiif(open_result(copy), tmp_path / "keep" / "x" / "..", overwrite=True)
    assert copy.is_dir() and (tmp_path / "keep" / "new.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep"]


def test_lights_help_shows_one_capture_folder(run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", WIDE)
    code, out, _ = run_cli("lights", "--help")
    assert code == 0
    assert "list[str]" not in out and "CAPTURE..." not in out, out
    assert "CAPTURE" in out and "<path>" in out


def test_lights_progress_bar_only_on_a_terminal(tmp_path, run_cli):
    """``tessera lights`` (48 images, one sphere) shows a bar on a terminal and nothing on a pipe."""
    code, _, err = run_cli("simulate", "--scene", "dome-sphere", "--out", tmp_path / "ds")
    assert code == 0, err
    (tmp_path / "tty").mkdir()
    (tmp_path / "pipe").mkdir()
    code, out, term = _run_on_terminal(["lights", tmp_path / "ds", "--out", "l.lp"], tmp_path / "tty")
    assert code == 0, term
    assert "lights" in term and "100.0%" in term, f"no progress bar on the terminal: {term[-300:]!r}"
    proc = _run(["lights", tmp_path / "ds", "--out", "l.lp"], tmp_path / "pipe")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", f"stderr is not a terminal, yet: {proc.stderr[:300]!r}"
    assert proc.stdout.strip() == out.strip()


def test_the_console_scripts_module_imports_nothing():
    # multiprocessing runs the script again in every local worker: what the script's module
    # imports, each worker imports
    code = ("import sys; before = set(sys.modules); import workers.entry; "
            "new = sorted(set(sys.modules) - before); print(new)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    new = eval(out.stdout)
    assert new == ["workers.entry"] or set(new) <= {"workers", "workers.entry"}, new
    from workers.runtime.forkserver import PRELOAD as FORKSERVER_PRELOAD

    assert not any(m.startswith("workers.cli") for m in FORKSERVER_PRELOAD)


def test_fit_refuses_an_existing_out_before_starting_a_cluster(tmp_path, monkeypatch, run_cli):
    # the fit command starts its cluster early (while it imports the fit); a command that is
    # refused anyway must not start one first
    import workers.runtime.cluster

    started = []
    monkeypatch.setattr(workers.runtime.cluster, "get_client", lambda *a, **k: started.append(1) or 1 / 0)
    (tmp_path / "r.zarr").mkdir()
    code, _, err = run_cli("fit", tmp_path, "--out", tmp_path / "r.zarr")
    assert code == 2 and "--out" in err and "exists" in err and "--overwrite" in err, err
    assert started == []
