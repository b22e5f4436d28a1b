"""A job's options are validated at submit: a bad one is a 422 naming its field path, through HTTP.

The options are :class:`pipeline.options.CampaignOptions`, the models the command line declares
its flags from; the OpenAPI schema and ``tessera ... --help`` list the same choices.
"""

from __future__ import annotations

import re

import pytest
import typer

from pipeline.bases import BASES
from pipeline.io.raw import DEMOSAICS
from pipeline.solvers import SOLVERS
from tests.api.helpers import PREFIX, capture_files, files_payload, lambert_capture, new_institution


@pytest.fixture
def campaign(client, tmp_path):
    """A campaign whose one tile has a valid capture set (so a good job is accepted)."""
    h = new_institution(client, "O")
    c = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    assert client.post(f"{PREFIX}/campaigns/{c['id']}/tiles/t00/files", files=files_payload(cap),
                       headers=h).status_code == 201
    return client, h, c["id"]


BAD = {
    "solver": ({"fit": {"solver": "magic"}}, ["body", "params", "fit", "solver"], "not a known solver"),
    "basis": ({"fit": {"basis": "ptm9"}}, ["body", "params", "fit", "basis"], "not a known basis"),
    "chunk": ({"stitch": {"chunk": 0}}, ["body", "params", "stitch", "chunk"], "greater than or equal to 16"),
    "fit-chunk": ({"fit_chunk": "big"}, ["body", "params", "fit_chunk"], "valid integer"),
    "thresholds-outside": ({"fit": {"n_classes": 3, "thresholds": [0.2, 1.5]}},
                           ["body", "params", "fit", "thresholds"], "1.5 is outside (0, 1)"),
    "thresholds-classes": ({"fit": {"thresholds": [0.3]}}, ["body", "params", "fit", "thresholds"],
                           "disagree with n_classes 3"),
    "misspelled-key": ({"fit": {"solvr": "qr"}}, ["body", "params", "fit", "solvr"], "Extra inputs are not permitted"),
    "misspelled-top-key": ({"calibrate_light": False}, ["body", "params", "calibrate_light"],
                           "Extra inputs are not permitted"),
}


@pytest.mark.parametrize("kind", BAD, ids=list(BAD))
def test_a_bad_option_is_a_422_naming_its_field(campaign, kind):
    client, h, cid = campaign
    params, loc, message = BAD[kind]
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": params}, headers=h)
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert [e["loc"] for e in errors] == [loc], errors
    assert message in errors[0]["msg"], errors
    assert client.get(f"{PREFIX}/jobs", headers=h).json()["count"] == 0  # nothing queued


def test_good_options_are_queued_as_validated(campaign):
    client, h, cid = campaign
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": {"fit": {"solver": "lts", "thresholds": [0.2, 0.6]},
                                                                      "fit_chunk": "128"}}, headers=h)
    assert r.status_code == 202, r.text
    params = r.json()["params"]
    assert params["fit"]["solver"] == "lts" and params["fit"]["thresholds"] == [0.2, 0.6]
    assert params["fit_chunk"] == 128 and params["stitch"]["chunk"] == 512  # coerced once, defaults filled in


def _cli_choices(command: str, flag: str) -> list[str]:
    from workers.cli import app

    click_cmd = typer.main.get_command(app).commands[command]
    param = next(p for p in click_cmd.params if flag in p.opts)
    found = re.search(r"One of: ([^.]+)\.", param.help)
    assert found, f"tessera {command} --help does not list the choices of {flag}: {param.help!r}"
    return found.group(1).split(", ")


def test_cli_help_and_openapi_list_the_same_choices(client):
    schemas = client.get(f"{PREFIX}/openapi.json").json()["components"]["schemas"]
    fit = schemas["FitOptions"]["properties"]
    assert "params" in schemas["JobCreate"]["properties"]
    for field, flag in (("solver", "--solver"), ("basis", "--basis"), ("normals", "--normals"), ("dtype", "--dtype"),
                        ("demosaic", "--demosaic")):
        api = fit[field]["enum"]
        assert _cli_choices("fit", flag) == api, field
        if field in ("solver", "basis", "demosaic"):
            assert _cli_choices("run", flag) == api, field
    assert _cli_choices("ingest", "--demosaic") == fit["demosaic"]["enum"] == list(DEMOSAICS)
    # from the registries: a basis registered there is offered by both at once
    assert fit["basis"]["enum"] == sorted(BASES) and fit["solver"]["enum"] == list(SOLVERS)
    # every option is in the schema, with its description
    for name in ("FitOptions", "StitchOptions", "CampaignOptions"):
        props = schemas[name]["properties"]
        assert props and all(p.get("description") for p in props.values()), name
    assert set(schemas["CampaignOptions"]["properties"]) == {"fit", "stitch", "calibrate_lights", "keep_tiles",
                                                             "fit_chunk", "relearn_basis"}
