"""``tessera serve --demo``: once the service is up, put a small simulated campaign through it over HTTP
and print the viewer link of the result (what an institution would do, end to end)."""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

from pipeline.simulate import render
from pipeline.simulate.scene import load_scene
from pipeline.simulate.writer import write_simulation

logger = logging.getLogger(__name__)

PREFIX = "/api/v1"


def simulate_campaign(out: Path, *, tile_size: int = 128, lights: int = 16) -> Path:
    """SIM's ``ceiling`` preset as a 1 x 2 campaign of ``tile_size`` tiles."""
    scene = load_scene("ceiling", {"campaign": {"tiles": [1, 2], "tile_size": [tile_size, tile_size],
                                                "overlap": 0.3, "sphere_radius": 10.0},
                                   "lights": {"count": lights}})
    return write_simulation(render(scene), out)


def run_demo(base_url: str, admin_key: str, *, timeout: float = 900.0, tile_size: int = 128) -> str:
    """Institution, campaign, upload, job, wait; returns a signed viewer link (valid 12 h)."""
    import httpx  # lazy: httpx, loaded when run_demo() runs

    with tempfile.TemporaryDirectory(prefix="tessera-demo-") as tmp, \
            httpx.Client(base_url=base_url + PREFIX, timeout=120) as http:
        root = simulate_campaign(Path(tmp) / "campaign", tile_size=tile_size)
        doc = json.loads((root / "campaign.json").read_text())
        name = f"demo {time.strftime('%Y-%m-%d %H:%M:%S')}"
        r = http.post("/institutions", json={"name": name}, headers={"X-Admin-Key": admin_key})
        r.raise_for_status()
        h = {"X-API-Key": r.json()["api_key"]["key"]}
        tiles = [{"name": t["name"], **({"position": t["position"]} if t.get("position") else {})}
                 for t in doc["tiles"]]
        cid = http.post("/campaigns", json={"name": doc["name"], "tiles": tiles}, headers=h).raise_for_status().json()["id"]
        for t in tiles:
            files = [("files", (p.name, p.read_bytes())) for p in sorted((root / t["name"]).iterdir()) if p.is_file()]
            http.post(f"/campaigns/{cid}/tiles/{t['name']}/files", files=files, headers=h).raise_for_status()
        job = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}}, headers=h)
        job.raise_for_status()
        job_id = job.json()["id"]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            status = http.get(f"/jobs/{job_id}", headers=h).json()
            if status["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.5)
        else:
            raise TimeoutError(f"demo job {job_id} did not finish in {timeout:g} s")
        if status["status"] != "succeeded":
            raise RuntimeError(f"demo job {job_id} {status['status']}: {status.get('error')}")
        return http.post(f"/results/{job_id}/viewer-token", headers=h).raise_for_status().json()["url"]
