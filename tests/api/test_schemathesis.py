"""The whole HTTP API against its own OpenAPI document, as `schemathesis run --checks all` does
it: every check (server errors, status codes, content types, headers, response schemas,
negative data rejected, positive data accepted, Allow headers, missing required headers, auth,
use after free, resource availability, ...) over every phase (examples, coverage, fuzzing,
stateful: links from POST /v1/jobs and POST /v1/calibrations to their status, result, plot,
events and cancel) of every operation, in process through schemathesis' engine on the ASGI app.
Any failure fails the test, not only 5xx.

Two tests in two files, so that pytest-xdist runs them on two workers at once: the coverage
phase (~3-4 min) is tests/api/test_schemathesis_coverage.py, in the acceptance run only (CI's
15 min); the examples, fuzzing and stateful phases are `test_examples_fuzzing_stateful`
here, with 50 generated cases per operation and phase in the default run and 100 (the live
run's --max-examples 100) in the acceptance run (`bash scripts/test -m acceptance`).

The store is a real SQLite database seeded with tuning jobs and calibrations in every state
(a real calibration run to success by a real worker); their ids are the `job_id` and
`calibration_id` examples, so the examples and coverage phases hit existing ones too. The only
422s accepted for schema-valid bodies are the documented cross-field rules
(tests/api/schemathesis_hooks.py). Event streams are short (`sse_max_s`), so they are tested
too.

The coverage phase runs on every operation. Its cases of the document bodies are sent once
each (`schemathesis_hooks.CoverageRepeats`): POST /v1/jobs generates ~72 000 (4 media types x
4 per-controller variants of JobSpec, each holding 6 scenario documents), POST /v1/simulate
~3 800; the same mutation of a controller-independent field is sent in one variant, the YAML
types get a sample (the live run, `python -m tests.api.live_schemathesis`, sends them all; so
does this test with `TUNER_TEST_ALL_COVERAGE=1`, ~15 min). `pytest -s` prints the cases and
seconds of each phase and what the coverage phase generated and sent, with the answers.

The coverage phase builds its body cases on the body's example: the OpenAPI's own example of
JobSpec, and a valid CalibrationRequest added to this copy of the document (`BODY_EXAMPLES`;
without, its template had search bounds with low == high and every positive case was refused by
that one rule), and a case's Idempotency-Key is made its own (`schemathesis_hooks.unique_idempotency_key`;
the template's one key made each accepted body after the first a 409 replay). Schemathesis'
error feedback is off: it misreads our problem fields (see the config).

Simulations run on CasADi's virtual machine (`TUNER_NO_COMPILE=1`): each new scenario structure
(delay, friction, dead band, loads, sample count...) is a new model, ~0.3 s to build there
against ~3 s to compile; the contract does not depend on how the rollout is executed."""

from __future__ import annotations

import hashlib
import importlib
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from schemathesis.checks import CHECKS
from schemathesis.engine import Status, events, from_schema

from api import calibration_services as cal
from api import create_app
from jobs.connect import open_store
from jobs.store import JobState, JobStore
from jobs.worker import Worker
from tests.api import schemathesis_hooks
from tests.api.conftest import gainset_doc, make_settings

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

MAX_EXAMPLES = 100  # per operation and phase, as the live run's --max-examples 100 (`-m acceptance`)
DEFAULT_EXAMPLES = 50  # the same in the default run (fuzzing: ~30 s instead of ~60 s)
CAMPAIGN_EXAMPLES = 15  # the same for /v1/campaigns operations
SEED = 20261216
RECORDINGS = Path(__file__).resolve().parents[2] / "examples" / "recordings"
DOCUMENT_OPERATIONS = ("POST /v1/jobs", "POST /v1/simulate", "POST /v1/calibrations")


def _first_rows(name: str, rows: int = 300) -> str:
    lines = (RECORDINGS / name).read_text().splitlines()
    return "\n".join(lines[: rows + 1]) + "\n"


CALIBRATION = {
    "name": "seeded", "base": "paper-30m",
    "runs": {"fit-a.csv": _first_rows("fit-a.csv")},
    "holdout": {"holdout.csv": _first_rows("holdout.csv")},
    "parameters": {"truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
                   "truth_factors.viscous_damping": {"low": 0.5, "high": 2.0}},
    "starts": 1, "max_evaluations": 20,
}  # fmt: skip
"""A calibration that runs in about a second: 2 parameters, one start, 300-sample runs."""


def _seed(store: JobStore) -> dict[str, list[str]]:
    """Tuning jobs and calibrations in every state (succeeded, failed, running, queued,
    cancelled), the ids of each kind in that order. The calibration that succeeds is run by a
    real worker, so its result and fit plot exist. Jobs of both kinds share one queue and
    `claim` takes the oldest queued one: each is claimed right after it is submitted."""
    settings = make_settings()

    def tuning() -> str:
        return store.submit({"seeded": len(ids["job_id"])})[0].id

    def calibration() -> str:
        checked = cal.check_calibration(cal.from_document(CALIBRATION))
        return cal.submit_calibration(store, settings, checked, None)[0].id

    def claim(job_id: str) -> str:
        claimed = store.claim("schemathesis", 3600.0)
        assert claimed is not None and claimed.id == job_id and claimed.lease_token is not None
        return claimed.lease_token

    ids: dict[str, list[str]] = {"job_id": [], "calibration_id": []}
    for kind, submit in (("job_id", tuning), ("calibration_id", calibration)):
        done = submit()
        if kind == "calibration_id":
            assert Worker(store, heartbeat_s=0.1, poll_s=0.05, lease_s=30.0).run_once()
            assert store.get(done).state is JobState.SUCCEEDED, store.get(done).error
        else:
            store.complete(done, claim(done), gainset_doc())
        failed = submit()
        store.fail(failed, claim(failed), "RuntimeError: seeded failure")
        running = submit()
        claim(running)
        ids[kind] += [done, failed, running]
    for kind, submit in (("job_id", tuning), ("calibration_id", calibration)):
        queued, cancelled = submit(), submit()
        store.request_cancel(cancelled)
        ids[kind] += [queued, cancelled]
    return ids


@pytest.fixture(scope="module")
def virtual_machine() -> Iterator[None]:
    """`TUNER_NO_COMPILE=1` for this module; the models it builds are dropped afterwards (the
    in-process caches do not know how a model runs: later tests reload native code)."""
    from tuner import compile as compile_mod
    from tuner import rollout

    simulate_mod = importlib.import_module("tuner.simulate")  # `tuner.simulate` is a function

    compile_mod.model_fingerprint()  # cached with the compiler the rest of the session uses
    old = os.environ.get("TUNER_NO_COMPILE")
    os.environ["TUNER_NO_COMPILE"] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("TUNER_NO_COMPILE", None)
        else:
            os.environ["TUNER_NO_COMPILE"] = old
        rollout._compiled.cache_clear()
        rollout._time_load_native.cache_clear()
        simulate_mod._PREPARED.clear()


@pytest.fixture(scope="module")
def seeded(virtual_machine: None) -> Iterator[tuple[JobStore, dict[str, list[str]]]]:
    tmp = Path(tempfile.mkdtemp(prefix="tuner-schemathesis-"))
    store = open_store(f"sqlite:///{tmp / 'jobs.db'}")
    try:
        campaigns = _seed_campaigns(store, ("safe", "unsafe", "none"))
        ids: dict[str, list[Any]] = {**_seed(store), "n": [0, 1], "name": ["a.csv"]}
        ids["campaign_id"] = campaigns + _seed_campaigns(store, ("queued",))
        yield store, ids
    finally:
        store.close()
        shutil.rmtree(tmp, ignore_errors=True)


def _seed_campaigns(store: JobStore, outcomes: tuple[str, ...]) -> list[str]:
    """Campaigns with runs, one per outcome: round 0 succeeded with safe gains (`safe`), found
    none (`unsafe`: its gains are a 422), queued (POST .../rounds: 409) or no round (`none`: POST
    .../rounds queues one; no worker runs in this test, so no round ever runs). `claim` takes
    the oldest queued job: the finished rounds are seeded before `_seed` leaves queued jobs."""
    from tests.api.test_campaigns_http import fake_round, short_run

    class Ctx:
        inputs = {"runs": {"a.csv": ""}}

        def progress(self, *args: Any, **kw: Any) -> None: ...

    ids = []
    run = short_run("fit-a.csv")
    for outcome in outcomes:
        doc = {"base": "rig-30m", "tuning": {"budget": {"max_wall_s": 1, "max_simulations": 10}}}
        c, _ = store.create_campaign(doc)
        store.add_runs(c.id, {"a.csv": (run, hashlib.sha256(run.encode()).hexdigest(), 200)})
        ids.append(c.id)
        if outcome == "none":
            continue
        r, _ = store.start_round(c.id, lambda runs, earlier: ({"runs": {"a.csv": ""}}, {"runs": runs}))
        if outcome != "queued":
            claimed = store.claim("schemathesis", 3600.0)
            assert claimed is not None and claimed.id == r.job.id and claimed.lease_token
            store.complete(claimed.id, claimed.lease_token, fake_round(safe=outcome == "safe")(r.job.spec, Ctx()))
    return ids


def _with_id_examples(doc: dict[str, Any], ids: dict[str, list[Any]]) -> None:
    """The seeded ids as examples of every `job_id` / `calibration_id` path parameter."""
    for item in doc["paths"].values():
        for operation in item.values():
            for param in operation.get("parameters", []):
                values = ids.get(param.get("name"))
                if values is not None and param.get("in") == "path":
                    stem = param["name"].removesuffix("_id")
                    param["examples"] = {f"{stem}{i}": {"value": v} for i, v in enumerate(values)}


BODY_EXAMPLES = {("/v1/calibrations", "post"): CALIBRATION}  # POST /v1/campaigns has its own
"""Valid bodies as the examples of the document request bodies (JSON and YAML) where the
OpenAPI has none (POST /v1/jobs has its own, `api.routes.JOB_EXAMPLE`; a calibration's needs
recorded runs inline, too big for the document). The coverage phase builds its cases on the
body's example when there is one; without, on a generated template whose search bounds have
`low == high`, which every positive case inherits: all of them were refused by that one
cross-field rule (`low < high`), so positive data acceptance was never really judged."""


def _with_body_examples(doc: dict[str, Any]) -> None:
    for (path, method), example in BODY_EXAMPLES.items():
        for media, content in doc["paths"][path][method]["requestBody"]["content"].items():
            if media != "multipart/form-data":  # the upload form has its own schema
                content.setdefault("example", example)


def _failures(event: events.ScenarioFinished, out: dict[str, str]) -> None:
    """Each distinct failure (phase, operation, check, title, message) with one request."""
    for checks in event.recorder.checks.values():
        for check in checks:
            if check.failure_info is not None:
                failure = check.failure_info.failure
                head = (
                    f"{event.phase.value} {event.label}: {check.name}: {failure.title} "
                    f"({failure.message[:300]})"
                )
                out.setdefault(head, check.failure_info.code_sample[:1500])


PHASES = ("examples", "coverage", "fuzzing", "stateful")


def run_phases(
    seeded: tuple[JobStore, dict[str, list[Any]]], phases: tuple[str, ...], max_examples: int
) -> None:
    """Every check over `phases` of every operation (the others off), `max_examples` per operation
    and phase (the /v1/campaigns operations: at most `CAMPAIGN_EXAMPLES`); fails on any failure
    or error, or when an operation, a phase or a document media type was never reached."""
    store, ids = seeded
    app = create_app(make_settings(sse_poll_s=0.01, sse_max_s=0.05), store=store)
    _with_id_examples(app.openapi(), ids)
    _with_body_examples(app.openapi())
    paths = set(app.openapi()["paths"])
    not_ours = sorted(p for p in paths if not (p.startswith("/v1/") or p in {
        "/healthz", "/readyz", "/metrics"}))  # fmt: skip
    assert not not_ours, f"routes in the OpenAPI that no schemathesis test knows: {not_ours}"
    config = schemathesis.Config.from_dict(
        {
            "seed": SEED,
            "continue-on-failure": True,  # every failure in one run, each operation to its end
            "checks": {name: {"enabled": True} for name in CHECKS.get_all_names()
                       if name != "max_response_time"},  # fmt: skip
            "phases": {name: {"enabled": name in phases} for name in PHASES}
            | {
                # Schemathesis' error feedback (a generation heuristic, not a check or a phase:
                # it rewrites the schema from the 422s it reads) takes the `body.` prefix of our
                # problem fields for a property named `body`, then sends `{"body": {}, ...}` as
                # schema-valid data: a false positive_data_acceptance failure
                "fuzzing": {"enabled": "fuzzing" in phases, "error-feedback": {"enabled": False}},
            },
            "generation": {"max-examples": max_examples, "mode": "all"},
            # the campaign routes: fewer examples (their bodies are small; the run keeps its time)
            "operations": [{"include-path-regex": "^/v1/campaigns",
                            "generation": {"max-examples": min(CAMPAIGN_EXAMPLES, max_examples)}}],  # fmt: skip
        }
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)
    repeats = schemathesis_hooks.CoverageRepeats(
        send_all=os.environ.get("TUNER_TEST_ALL_COVERAGE") == "1"
    )
    schema.hook("filter_case")(repeats)
    schema.hook("map_case")(schemathesis_hooks.unique_idempotency_key)
    schemathesis_hooks.accepted_reasons.clear()
    failures: dict[str, str] = {}
    errors: list[str] = []
    tested: dict[str, set[str]] = {}
    cases: Counter[str] = Counter()
    seconds: Counter[str] = Counter()
    coverage_cases: Counter[str] = Counter()
    coverage_s: Counter[str] = Counter()
    campaign_s: Counter[str] = Counter()  # seconds of the /v1/campaigns operations per phase
    answers: Counter[tuple[str, str, int]] = Counter()
    started = time.monotonic()
    for event in from_schema(schema).execute():
        if isinstance(event, events.PhaseStarted):
            started = time.monotonic()
        elif isinstance(event, events.PhaseFinished):
            seconds[event.phase.name.value] += time.monotonic() - started
        elif isinstance(event, events.ScenarioFinished):
            phase = event.phase.value
            cases[phase] += len(event.recorder.cases)
            if "/v1/campaigns" in (event.label or ""):
                campaign_s[phase] += event.elapsed_time
            if phase == "coverage":
                coverage_cases[event.label or ""] += len(event.recorder.cases)
                coverage_s[event.label or ""] += event.elapsed_time
                for case_id, node in event.recorder.cases.items():
                    response = event.recorder.interactions.get(case_id)
                    if response is not None and response.response is not None:
                        mode = node.value.meta.generation.mode.value if node.value.meta else "?"
                        answers[(event.label or "", mode, response.response.status_code)] += 1
            if event.status is not Status.SKIP:
                tested.setdefault(phase, set()).add(event.label or "")
            if event.status in (Status.FAILURE, Status.ERROR):
                _failures(event, failures)
                if event.status is Status.ERROR:
                    errors.append(f"{phase} {event.label}: error")
        elif isinstance(event, events.NonFatalError | events.FatalError):
            errors.append(str(getattr(event, "info", event))[:500])
    lines = [f"{phase}: {cases[phase]} cases, {seconds[phase]:.1f} s" for phase in seconds]
    for label in DOCUMENT_OPERATIONS:
        generated = sum(n for (op, _), n in repeats.generated.items() if op == label)
        statuses = {f"{m} {code}": n for (op, m, code), n in sorted(answers.items()) if op == label}
        lines.append(
            f"coverage {label}: {coverage_cases[label]} cases sent of {generated} generated, "
            f"{coverage_s[label]:.1f} s; answers {statuses}"
        )
    lines.append("campaign operations: " + ", ".join(f"{p} {t:.1f} s" for p, t in campaign_s.items()))
    accepted = Counter(schemathesis_hooks.accepted_reasons).most_common(4)
    lines.append(f"cross-field 422s of schema-valid bodies: {accepted}")
    lines.append(f"stateful: {sorted(tested.get('stateful', set()))}")
    summary = "\n".join(lines)
    print(summary)
    assert not errors, "\n".join(errors)
    assert not failures, f"{len(failures)} distinct failures:\n" + "\n".join(
        f"{head}\n{sample}" for head, sample in sorted(failures.items())
    )
    operations = {f"{m.upper()} {p}" for p, item in app.openapi()["paths"].items() for m in item}
    for phase in {"coverage", "fuzzing"} & set(phases):
        missing = operations - tested.get(phase, set())
        assert not missing, (phase, missing)
    assert set(phases) <= set(tested), (phases, sorted(tested))
    if "coverage" not in phases:
        return
    # every media type of every document body reached the server in the coverage phase
    for path, item in app.openapi()["paths"].items():
        for method, operation in item.items():
            label = f"{method.upper()} {path}"
            for media in operation.get("requestBody", {}).get("content", {}):
                assert repeats.sent[(label, media)] > 0, (label, media, summary)


@pytest.mark.parametrize(
    "max_examples", [pytest.param(MAX_EXAMPLES, marks=pytest.mark.acceptance), DEFAULT_EXAMPLES]
)
def test_examples_fuzzing_stateful(
    seeded: tuple[JobStore, dict[str, list[Any]]], max_examples: int
) -> None:
    """The examples, fuzzing and stateful phases (the coverage phase, its own ~3 min, is
    tests/api/test_schemathesis_coverage.py: another file, so another xdist worker runs it at the
    same time). Default run: `DEFAULT_EXAMPLES` (50) generated cases per operation and phase;
    `-m acceptance`: `MAX_EXAMPLES` (100), as the live run's --max-examples 100."""
    run_phases(seeded, ("examples", "fuzzing", "stateful"), max_examples)
