"""The best-objective history of a job that has no gain set (yet): read from its study of record,
the Optuna RDB study `job-<id>` the worker keeps in the job database (every improvement of the
search is a trial there, with the simulation count it was found at). The job page starts its
live chart from it, so a page opened half-way through a run shows the run so far.

Read-only: the storage is opened without creating tables or checking versions; no study (a job
not started, a store without an Optuna URL) is an empty history.
"""

from __future__ import annotations

import math
import threading
from typing import Any

from jobs.store import study_name


class StudyHistory:
    """`get(job_id)` -> [[simulations, best objective], ...], improving, from the study."""

    def __init__(self, url: str | None) -> None:
        self._url = url
        self._storage: Any = None
        self._unavailable = url is None
        self._lock = threading.Lock()

    def _open(self) -> Any:
        with self._lock:
            if self._storage is None and not self._unavailable:
                try:
                    from optuna.storages import RDBStorage

                    self._storage = RDBStorage(
                        str(self._url), skip_compatibility_check=True, skip_table_creation=True
                    )
                except Exception:  # no Optuna schema reachable: no histories
                    self._unavailable = True
            return self._storage

    def get(self, job_id: str) -> list[list[float]]:
        storage = self._open()
        if storage is None:
            return []
        try:
            from optuna.trial import TrialState

            study_id = storage.get_study_id_from_name(study_name(job_id))
            trials = storage.get_all_trials(study_id, deepcopy=False, states=(TrialState.COMPLETE,))
        except Exception:  # no such study (not started) or its tables do not exist
            return []
        points = []
        for t in trials:
            sims, value = t.user_attrs.get("simulations"), t.value
            if (
                t.user_attrs.get("feasible")
                and isinstance(sims, int | float)
                and isinstance(value, int | float)
                and math.isfinite(value)
                and value > 0
            ):
                points.append((float(sims), float(value)))
        out: list[list[float]] = []
        for sims, value in sorted(points):
            if not out or value < out[-1][1]:
                out.append([sims, value])
        return out
