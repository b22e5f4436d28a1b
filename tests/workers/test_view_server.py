"""`tessera view`'s server: an export served away from the base its ids name answers with its own ids."""

from __future__ import annotations

import json
import socket
import urllib.request

from pipeline.io.export_iiif import DEFAULT_BASE_URL
from workers.viewer.server import export_base, static_server


def _export(folder, base: str) -> None:
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"id": f"{base}manifest.json",
                                                      "items": [{"id": f"{base}iiif/colour"}]}))
    (folder / "iiif" / "colour").mkdir(parents=True)
    (folder / "iiif" / "colour" / "info.json").write_text(json.dumps({"id": f"{base}iiif/colour"}))
    (folder / "tile.png").write_bytes(f"not json: {base}".encode())


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read()


def test_an_export_served_on_another_port_names_the_port_it_is_served_at(tmp_path):
    _export(tmp_path / "a", DEFAULT_BASE_URL)
    _export(tmp_path / "b", DEFAULT_BASE_URL)
    assert export_base(tmp_path / "a") == DEFAULT_BASE_URL
    # another export on a port of its own, as `make demo` holds 8137 in another terminal
    with static_server(tmp_path / "b") as (other, _), static_server(tmp_path / "a") as (url, log):
        assert url != other and url != DEFAULT_BASE_URL
        manifest = json.loads(_get(f"{url}manifest.json"))
        assert manifest["id"] == f"{url}manifest.json" and manifest["items"][0]["id"] == f"{url}iiif/colour"
        assert json.loads(_get(f"{url}iiif/colour/info.json"))["id"] == f"{url}iiif/colour"
        assert _get(f"{url}tile.png") == f"not json: {DEFAULT_BASE_URL}".encode()  # only JSON is rewritten
        assert [code for code, _ in log] == [200, 200, 200]


def test_an_export_served_where_its_ids_say_is_served_as_written(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = f"http://127.0.0.1:{port}/"
    _export(tmp_path / "a", base)
    written = (tmp_path / "a" / "manifest.json").read_bytes()
    with static_server(tmp_path / "a", port=port) as (url, _):
        assert url == base and _get(f"{url}manifest.json") == written
