"""Service configuration: environment variables with the ``TUNER_`` prefix.

| variable | default | meaning |
|---|---|---|
| `TUNER_DATABASE_URL` | unset (the job store's SQLite default) | SQLAlchemy URL of the job store |
| `TUNER_API_KEYS` | empty | comma-separated `name:key` tenant keys (`X-API-Key` or `Authorization: Bearer`); a bare `key` is tenant `key-<sha256[:8]>` |
| `TUNER_API_KEYS_FILE` | unset | file of `name sha256hex [admin]` lines (keys not stored in clear) |
| `TUNER_ADMIN_KEYS` | empty | comma-separated `name:key` operator keys: they see every tenant's jobs |
| `TUNER_MAX_ACTIVE_JOBS_PER_TENANT` | 20 | queued + running jobs one tenant may have; more -> 429 with Retry-After |
| `TUNER_MAX_REQUEST_BYTES` | 1048576 | larger request bodies get 413 |
| `TUNER_MAX_CALIBRATION_BYTES` | 16777216 | the limit of `POST /v1/calibrations` and `POST /v1/campaigns/{id}/runs` instead (their bodies carry recorded runs: ~0.5 MB per 8 s run) |
| `TUNER_MAX_SIMULATIONS` | 100000 | per-job cap on `budget.max_simulations` |
| `TUNER_MAX_WALL_S` | 3600 | per-job cap on `budget.max_wall_s` [s] |
| `TUNER_BUDGET_POLICY` | `reject` | `reject`: an explicit budget above a cap is a 422 naming the field; `clamp`: lowered to the cap |
| `TUNER_WORKERS` | 1 | job worker processes `tuner serve` embeds (0: API only) |
| `TUNER_SSE_POLL_S` | 0.5 | how often `/v1/jobs/{id}/events` polls the store |
| `TUNER_SSE_MAX_S` | 600 | an event stream closes after this long (clients reconnect with `Last-Event-ID`) |
| `TUNER_MAX_CONCURRENT_SIMULATIONS` | 2 | `/v1/simulate` requests simulating at once (others wait) |
| `TUNER_DRAIN_TIMEOUT_S` | 60 | how long `serve` waits for workers to drain on shutdown |
| `TUNER_HTTP_LOOP` | `asyncio` | uvicorn's event loop: `asyncio` serves saturated keep-alive connections in turn; `uvloop` has ~25 % more peak throughput but lets some connections wait seconds under load (`bench.service --status` compares them) |

Auth is on when any key is configured (the three key settings together); with none, every request
is served and sees every job. See `api.auth`.

Budget caps, whatever the policy: a budget the client did not set explicitly (a default filled in
by `tuner.service.validate_job`) is always lowered to the cap silently; the job's status shows the
effective spec's budget.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

if TYPE_CHECKING:
    from api.auth import Keyring


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TUNER_", extra="ignore")

    database_url: str | None = None
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    api_keys_file: Path | None = None
    admin_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    max_active_jobs_per_tenant: Annotated[int, Field(ge=1)] = 20
    max_request_bytes: Annotated[int, Field(ge=1024)] = 1_048_576
    max_calibration_bytes: Annotated[int, Field(ge=1024)] = 16_777_216
    max_simulations: Annotated[int, Field(ge=1)] = 100_000
    max_wall_s: Annotated[float, Field(gt=0)] = 3600.0
    budget_policy: Literal["reject", "clamp"] = "reject"
    workers: Annotated[int, Field(ge=0)] = 1
    sse_poll_s: Annotated[float, Field(gt=0)] = 0.5
    sse_max_s: Annotated[float, Field(gt=0)] = 600.0
    max_concurrent_simulations: Annotated[int, Field(ge=1)] = 2
    drain_timeout_s: Annotated[float, Field(ge=0)] = 60.0
    http_loop: Literal["asyncio", "uvloop"] = "asyncio"

    @field_validator("api_keys", "admin_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: Any) -> Any:
        if value is None:
            return []
        if isinstance(value, str):
            return [k.strip() for k in value.split(",") if k.strip()]
        return value

    @cached_property
    def keyring(self) -> Keyring:
        """The accepted keys of the three key settings (`InvalidInput` naming a bad entry)."""
        from api.auth import Keyring, parse_key_entries, parse_keys_file

        entries = parse_key_entries(self.api_keys, admin=False, field="TUNER_API_KEYS")
        if self.api_keys_file is not None:
            entries += parse_keys_file(self.api_keys_file)
        entries += parse_key_entries(self.admin_keys, admin=True, field="TUNER_ADMIN_KEYS")
        return Keyring(entries)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys or self.admin_keys or self.api_keys_file)
