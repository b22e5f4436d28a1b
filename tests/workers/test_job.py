"""A job as a library (workers/job/) and on the command line (`tessera job JOB.json`)."""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from types import SimpleNamespace

import fsspec
import numpy as np
import pytest

from pipeline.errors import CaptureError, FormatError, ParameterError, Problem
from pipeline.io.result import open_result
from workers.job import JobSpec, JobStore, load_job, run_job


def _write(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc))
    return path


# ---------------------------------------------------------------------------------- the description


def test_relative_paths_are_taken_from_the_description_s_folder(tmp_path):
    job = load_job(_write(tmp_path / "job.json", {"campaign": "cap", "out": "/abs/result",
                                                  "params": {"fit": {"solver": "lts"}}}))
    assert job.campaign == str(tmp_path / "cap") and job.out == "/abs/result"
    assert job.params.fit.solver == "lts" and job.export and job.store is None


@pytest.mark.parametrize("doc,message", [
    ({"campaign": "c", "out": "r", "params": {"fit": {"solver": "foo"}}}, r"job.json: params.fit.solver 'foo': not a known solver; use one of "),
    ({"campaign": "c"}, r"job.json: out: Field required"),
    ({"campaign": "c", "out": "r", "outt": 1}, r"job.json: outt 1: Extra inputs"),
    ({"campaign": "s3://b/c", "out": "r"}, r"campaign 's3://b/c': a URL needs the store"),
    ({"campaign": "c", "out": "r", "store": {"url": "memory://x"}}, r"campaign 'c': give its URL in the store"),
])
def test_a_bad_description_names_the_file_and_the_field(tmp_path, doc, message):
    with pytest.raises(ParameterError, match=message):
        load_job(_write(tmp_path / "job.json", doc))


def test_a_description_that_is_not_json_or_not_there_is_refused(tmp_path):
    (tmp_path / "job.json").write_text("{campaign: x")
    with pytest.raises(FormatError, match=r"job.json: not JSON .*line 1"):
        load_job(tmp_path / "job.json")
    with pytest.raises(ParameterError, match=r"job description .*nowhere.json: cannot be read"):
        load_job(tmp_path / "nowhere.json")


def test_the_service_s_description_of_a_job_is_one_tessera_job_runs(tmp_path):
    """What the runner hands an attempt, written to a file, is the same job for `tessera job`."""
    from api.jobs.runner import JobRunner
    from api.settings import Settings
    from api.storage import Storage

    settings = Settings(data_dir=tmp_path / "data", run_jobs=False)
    for storage in (Storage(tmp_path / "data"), Storage(tmp_path / "data", f"memory://svc-{uuid.uuid4().hex[:8]}")):
        runner = JobRunner(settings, None, storage)
        row = SimpleNamespace(institution_id="i", campaign_id="c", id="j", params={"fit_chunk": 64}, export=False)
        description = runner._description(row)
        job = load_job(_write(tmp_path / "job.json", description))
        assert job == JobSpec.model_validate(description) and job.params.fit_chunk == 64 and not job.export
        assert job.campaign.endswith("institutions/i/campaigns/c/capture") and job.out.endswith("jobs/j/result")
        assert (job.store is None) == (not storage.remote)


# ---------------------------------------------------------------------------------- a staged job


def refuse(campaign_dir: Path, out: Path, *, options, scheduler=None, progress=None) -> Path:
    """A job function that finds a bad file in its (staged) capture folder."""
    raise CaptureError([Problem(Path(campaign_dir) / "t00" / "lights.lp", "3 rows, 4 images", 3)])


def _memory_campaign() -> tuple[str, fsspec.AbstractFileSystem]:
    fs = fsspec.filesystem("memory")
    root = f"/job-{uuid.uuid4().hex[:8]}"
    fs.pipe_file(f"{root}/capture/campaign.json", json.dumps({"name": "c", "tiles": [{"name": "t00"}]}).encode())
    fs.pipe_file(f"{root}/capture/t00/a.lp", b"1\na.png 0 0 1\n")
    return root, fs


def test_a_staged_job_runs_on_copies_and_puts_its_result_back(tmp_path):
    root, fs = _memory_campaign()
    job = JobSpec(campaign=f"memory://{root}/capture", out=f"memory://{root}/jobs/j/result", export=False,
                  store=JobStore(url=f"memory://{root}", scratch=str(tmp_path / "scratch")),
                  function="tests.api.jobfuncs:quick")
    seen = []
    result = run_job(job, progress=lambda f, s: seen.append(s), note=lambda m, level: seen.append(m))
    assert result == f"memory://{root}/jobs/j/result"
    assert json.loads(fs.cat_file(f"{root}/jobs/j/result/done.json"))["tiles"] == ["t00"]
    assert seen[0] == "staging the capture files from the store into a scratch folder" and "upload" in seen
    assert list((tmp_path / "scratch").iterdir()) == []  # the scratch copies are gone


def test_a_staged_job_s_capture_error_names_the_store_s_files(tmp_path):
    root, _ = _memory_campaign()
    job = JobSpec(campaign=f"memory://{root}/capture", out=f"memory://{root}/jobs/j/result",
                  store=JobStore(url=f"memory://{root}", scratch=str(tmp_path / "scratch")),
                  function="tests.workers.test_job:refuse")
    with pytest.raises(CaptureError) as caught:
        run_job(job)
    [problem] = caught.value.problems
    assert (str(problem.path), problem.line) == (f"memory://{root}/capture/t00/lights.lp", 3)
    assert list((tmp_path / "scratch").iterdir()) == []


# ---------------------------------------------------------------------------------- tessera job


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    """SIM's ceiling preset shrunk to a 1 x 2 campaign of 64 x 64 tiles, 12 lights."""
    from pipeline.simulate import render
    from pipeline.simulate.scene import load_scene
    from pipeline.simulate.writer import write_simulation

    scene = load_scene("ceiling", {"campaign": {"tiles": [1, 2], "tile_size": [64, 64], "overlap": 0.3,
                                                "sphere_radius": 8.0}, "lights": {"count": 12}})
    return write_simulation(render(scene), tmp_path_factory.mktemp("sim") / "campaign")


@pytest.mark.slow
def test_tessera_job_runs_the_campaign_and_exports_it_beside_the_result(campaign, tmp_path, run_cli):
    description = _write(tmp_path / "job.json", {"campaign": str(campaign), "out": "jobs/j/result",
                                                 "params": {"fit": {"basis": "ptm"}, "fit_chunk": 64}})
    code, out, err = run_cli("job", description)
    assert code == 0, err
    folder = tmp_path / "jobs" / "j"
    assert out.splitlines() == [f"result {folder / 'result'}", f"export {folder / 'export'}",
                                f"export.zip {folder / 'export.zip'}"]
    res = open_result(folder / "result")
    assert res.width > 64 and res.attrs["basis"] == "ptm"  # the two tiles, stitched
    assert np.isfinite(res.read("mean")).all()
    text = (folder / "export" / "erti.json").read_text()
    assert sorted(json.loads(text)["source"]) == ["t00.zarr", "t01.zarr"] and str(tmp_path) not in text  # no path
    stamp = (folder / "result" / "zarr.json").stat().st_mtime_ns
    code, _, err = run_cli("job", description)  # as a re-run attempt: the finished result is reused
    assert code == 0, err
    assert (folder / "result" / "zarr.json").stat().st_mtime_ns == stamp


def test_tessera_job_refuses_a_bad_description_in_one_line(tmp_path, run_cli):
    code, out, err = run_cli("job", _write(tmp_path / "job.json", {"campaign": "c", "out": "r", "export": "maybe"}))
    assert code == 2 and out == ""
    assert err.strip().splitlines() == [f"tessera: error: {tmp_path / 'job.json'}: export 'maybe': Input should be a "
                                        "valid boolean, unable to interpret input"]


def test_the_service_s_default_job_is_the_library_s_campaign_job():
    """Else a store job of the default function would be staged whole instead of run as tasks on the store."""
    from api.settings import Settings
    from workers.job import DEFAULT_FUNCTION, load_function
    from workers.campaign.run import run_campaign

    assert Settings.model_fields["job_function"].default == DEFAULT_FUNCTION
    assert load_function(DEFAULT_FUNCTION) is run_campaign
