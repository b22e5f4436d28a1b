"""Service settings, read from the environment (prefix ``TESSERA_``) by pydantic-settings.

Nothing is built at import time: :func:`load_settings` builds and caches one :class:`Settings`,
the app factory (:func:`api.main.create_app`) takes it (or an override in tests) and every route
reads it through the ``SettingsDep`` dependency.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

GiB = 1024**3
MiB = 1024**2


class Settings(BaseSettings):
    """Everything the service can be configured with (env ``TESSERA_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix="TESSERA_", extra="ignore")

    api_prefix: str = "/api/v1"
    data_dir: Path = Field(Path("tessera-data"), description="Uploaded capture sets, results, the SQLite file.")
    storage_url: str | None = Field(
        None, description="fsspec URL of the data files (s3://bucket/prefix, memory://x, file:///shared); "
                          "default: local files under data_dir. S3 credentials: storage_options or the AWS env vars.")
    storage_options: dict = Field(
        default_factory=dict, description="fsspec options of storage_url as JSON, e.g. {\"key\": ..., \"secret\": ...}.")
    s3_endpoint_url: str | None = Field(
        None, description="Endpoint of an S3-compatible store (MinIO, Ceph, ...); default: AWS or AWS_ENDPOINT_URL.")
    scratch_dir: Path | None = Field(
        None, description="Local scratch for jobs and checks when storage_url is set; default: data_dir/scratch.")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default: a SQLite file `tessera.db` in data_dir."
    )
    scheduler: str | None = Field(
        None, description="dask scheduler address; default: the service starts a LocalCluster."
    )
    cluster: str | None = Field(
        None, description="Where jobs run (workers.runtime.cluster.get_client): local (default), a scheduler address, "
                          "slurm or kubernetes; `scheduler` is the older spelling of an address.")
    cluster_config: Path | None = Field(
        None, description="YAML file with the slurm:/kubernetes: cluster parameters (deploy/cluster.yaml).")
    cluster_workers: int | None = Field(None, ge=1, description="LocalCluster workers (default: cores).")
    cluster_processes: bool = Field(True, description="LocalCluster with worker processes (False: threads).")
    admin_key: SecretStr | None = Field(
        None, description="Key that may create institutions (header X-Admin-Key); unset: nobody can."
    )
    secret_key: SecretStr | None = Field(
        None, description="Signs viewer links; default: a random key kept in data_dir/secret-key."
    )
    public_url: str | None = Field(
        None, description="The service's public base URL (https://rti.example.org) in IIIF ids, manifests, viewer "
                          "links and upload Locations; default: the address it listens on (never the Host header).")
    trusted_proxies: list[str] = Field(
        default_factory=list, description="Addresses or networks of reverse proxies whose X-Forwarded-For / "
                                          "-Proto are believed; default: none (the peer's own address counts).")
    cors_origins: list[str] = Field(default_factory=list, description="Origins allowed by CORS (VRE front ends).")

    # upload limits
    max_file_bytes: int = Field(4 * GiB, ge=1, description="Largest single file.")
    max_request_bytes: int = Field(8 * GiB, ge=1, description="Largest multipart request or archive upload.")
    max_files_per_request: int = Field(1000, ge=1)
    max_files_per_tile: int = Field(2000, ge=1)
    max_archive_bytes: int = Field(16 * GiB, ge=1, description="Largest total uncompressed size of an archive.")
    max_archive_ratio: float = Field(50.0, gt=1, description="Largest uncompressed / compressed ratio.")
    max_archive_members: int = Field(5000, ge=1, description="Members of an archive, folders included.")
    max_tiles_per_campaign: int = Field(1000, ge=1, description="Tiles of one campaign.")
    max_open_uploads: int = Field(200, ge=1, description="Incomplete resumable uploads of one API key.")
    upload_expire_hours: float = Field(72.0, gt=0, description="Incomplete resumable uploads are deleted after this.")
    upload_idle_seconds: float = Field(
        900.0, gt=0, description="An incomplete resumable upload that received no bytes this long (one never "
                                 "PATCHed: since it was created) is deleted.")
    max_params_bytes: int = Field(64 * 1024, ge=1, description="Largest JSON of job parameters.")

    # jobs
    run_jobs: bool = Field(True, description="Start the job runner (dask) with the service.")
    job_function: str = Field(
        "workers.campaign.run:run_campaign",
        description="`module:function` with the signature of workers.campaign.run.run_campaign.",
    )
    job_poll_seconds: float = Field(1.0, gt=0)
    job_lease_seconds: float = Field(30.0, gt=0, description="A running job without heartbeat this long is re-run.")
    job_max_attempts: int = Field(3, ge=1)
    job_time_limit_seconds: float = Field(6 * 3600.0, gt=0, description="A job running longer is stopped (failed, "
                                                                        "naming this limit).")
    job_stop_grace_seconds: float = Field(
        3.0, gt=0, description="A job asked to stop (cancel, time limit) that has not stopped itself this long after "
                               "is ended, and the dask workers running its tasks are restarted: its cores are free "
                               "within this + job_poll_seconds + 2 s (workers with a nanny).")
    callback_timeout_seconds: float = Field(10.0, gt=0, description="Per attempt, connect and read.")
    callback_allow_hosts: list[str] = Field(
        default_factory=list, description="Callback hosts (names, addresses or networks such as 10.0.0.0/8) "
                                          "allowed although they are not public; default: public addresses only.")
    callback_workers: int = Field(4, ge=1, description="Callbacks sent at once (a pool outside the job runner).")
    callback_attempts: int = Field(3, ge=1, description="Tries of one callback before it is marked failed.")
    callback_backoff_seconds: float = Field(2.0, ge=0, description="Wait before the 2nd try; doubled after each.")

    # work per request, quotas and limits per institution
    max_image_pixels: int = Field(200_000_000, ge=1, description="Largest image (width x height) a header "
                                                                 "may claim; checked before any decode.")
    max_json_bytes: int = Field(MiB, ge=1, description="Largest body of a request that is not a file upload.")
    max_capture_json_bytes: int = Field(MiB, ge=1, description="Largest capture.json of a tile.")
    max_concurrent_jobs: int = Field(2, ge=1, description="Jobs of one institution running at once "
                                                          "(more wait queued).")
    max_campaigns: int = Field(500, ge=1, description="Campaigns of one institution.")
    max_stored_bytes: int = Field(500 * GiB, ge=1, description="Bytes one institution may store (files and "
                                                               "announced resumable uploads).")
    max_keys: int = Field(20, ge=1, description="Active API keys of one institution.")
    requests_per_minute: int = Field(3000, ge=1, description="Requests of one institution per minute and "
                                                             "server process (more: 429 with Retry-After).")
    min_stitch_chunk: int = Field(128, ge=16, description="Smallest params.stitch.chunk (pixels).")
    max_stitch_chunk: int = Field(4096, ge=16, description="Largest params.stitch.chunk (pixels).")
    auth_failures: int = Field(20, ge=1, description="Bad keys from one client address before it is locked out.")
    auth_lockout_seconds: float = Field(600.0, gt=0, description="Window of auth_failures, and the lockout.")
    iiif_upscale_side: int = Field(1024, ge=1, le=4096, description="An upscaled IIIF image (size ^...) is at most "
                                                                  "this or the layer's own size a side (400 beyond).")
    iiif_concurrency: int = Field(2, ge=1, description="IIIF image requests served at once per viewer link and "
                                                       "per API key, per server process (more: 429).")
    viewer_token_seconds: int = Field(12 * 3600, ge=60, description="Lifetime of a viewer link.")
    upload_lease_seconds: float = Field(60.0, gt=0, description="A PATCH holds its upload this long (renewed "
                                                                "while bytes arrive); others get 409.")
    header_timeout_seconds: float = Field(10.0, gt=0, description="A client must send a request's headers "
                                                                  "within this (slow clients are dropped), and "
                                                                  "leave no longer gap in a body.")
    min_body_rate: int = Field(500, ge=0, description="Bytes a second a request body must arrive at, over each "
                                                      "body_rate_window_seconds spent waiting for it (tus PATCHes "
                                                      "included; slower: 408); 0: no minimum.")
    body_rate_window_seconds: float = Field(10.0, gt=0, description="The window of min_body_rate.")
    keep_alive_seconds: float = Field(5.0, gt=0, description="Idle keep-alive connections are closed after this.")

    @property
    def fsspec_options(self) -> dict:
        """``storage_options`` plus the S3 endpoint, as fsspec (s3fs) takes them."""
        options = dict(self.storage_options)
        if self.s3_endpoint_url:
            options.setdefault("client_kwargs", {})
            options["client_kwargs"] = {**options["client_kwargs"], "endpoint_url": self.s3_endpoint_url}
        return options

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL, defaulting to a SQLite file beside the data."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(Path(self.data_dir) / 'tessera.db').resolve()}"


@lru_cache
def load_settings() -> Settings:
    """Build the settings from the environment once per process (cached)."""
    return Settings()
