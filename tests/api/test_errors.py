"""The one table of api/errors.py: every library error's HTTP status and wording, through HTTP."""

from __future__ import annotations

import pytest
from fastapi import FastAPI, HTTPException
from fastapi.testclient import TestClient

from api.errors import ERRORS, add_error_handlers, rule_of, status_of, tenant_message
from api.storage import UploadRefused
from pipeline.errors import CaptureError, FitError, ParameterError, Problem
from storage.store import StoreUnavailable

RAISED = {
    "refused": UploadRefused("file 'x.tif' is larger than 10 bytes", status=413),
    "capture": CaptureError([Problem("/srv/data/institutions/i/capture/t00/lights.lp", "3 rows, 4 images", 3)]),
    "store": StoreUnavailable("reading s3://b/x/campaign.json: the object store did not answer for 60 s"),
    "parameter": ParameterError("solver 'foo': not a known solver; use one of necf, qr, svd, lts"),
    "fit": FitError("tile t00: 2 lights, a PTM needs at least 6: capture more images"),
    "server": RuntimeError("cannot write /srv/data/secret/place.zarr"),
    "http": HTTPException(404, detail="campaign 'c' not found"),
}


@pytest.fixture(scope="module")
def client():
    app = FastAPI()
    add_error_handlers(app)

    @app.get("/{name}")
    def fail(name: str):
        raise RAISED[name]

    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize("name,status", [("refused", 413), ("capture", 422), ("store", 503), ("parameter", 422),
                                         ("fit", 422), ("server", 500), ("http", 404)])
def test_each_error_gets_its_status_from_the_table(client, name, status):
    r = client.get(f"/{name}")
    assert r.status_code == status, r.text
    assert status_of(RAISED[name]) == status or name == "http"


@pytest.mark.parametrize("name", ["refused", "store", "parameter", "fit"])
def test_an_error_the_tenant_can_act_on_is_said_in_full(client, name):
    assert client.get(f"/{name}").json() == {"detail": str(RAISED[name])}


def test_a_capture_error_lists_its_problems_by_file_name(client):
    body = client.get("/capture").json()
    assert body == {"detail": "capture set validation failed: 1 problem(s)",
                    "problems": [{"path": "lights.lp", "line": 3, "message": "3 rows, 4 images"}]}


def test_a_server_error_says_only_an_error_id(client, caplog):
    with caplog.at_level("ERROR", logger="api.errors"):
        detail = client.get("/server").json()["detail"]
    assert detail.startswith("internal error (error id ") and "/srv" not in detail
    error_id = detail.split("error id ", 1)[1].split(")")[0]
    assert any(error_id in r.getMessage() and r.exc_info for r in caplog.records)  # the details: the log only


def test_no_row_of_the_table_is_hidden_by_an_earlier_one():
    """The first matching row counts: a row below a row of one of its base classes would never be used."""
    for i, later in enumerate(ERRORS):
        for earlier in ERRORS[:i]:
            assert not issubclass(later.error, earlier.error), f"{later.error.__name__} is hidden by " \
                                                               f"{earlier.error.__name__}"
    assert ERRORS[-1].error is Exception and not ERRORS[-1].said  # the rest: the server's


def test_a_failed_job_says_the_library_error_and_names_an_unknown_one(tmp_path):
    """The job's words come from the same table: the store's error said as it is, another with its type."""
    root = tmp_path / "capture"
    assert tenant_message(RAISED["store"], root) == str(RAISED["store"])
    assert rule_of(RAISED["store"]).said and not rule_of(RAISED["server"]).said
    assert tenant_message(RuntimeError(f"cannot read {root / 't00' / 'a.png'}"), root) == \
        "RuntimeError: cannot read t00/a.png"
