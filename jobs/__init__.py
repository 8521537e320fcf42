"""The job queue: a durable store of tuning jobs (`jobs.store`) and the workers that run them
(`jobs.worker`, CLI command ``worker`` in `jobs.cli`). Sits between `tuner` and `api`."""

from jobs.connect import open_store
from jobs.store import Heartbeat, Job, JobState, JobStore

__all__ = ["Heartbeat", "Job", "JobState", "JobStore", "open_store"]
