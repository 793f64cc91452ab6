"""Sessions at scale: every trial of a config, with content-hash caching and resume,
trials in parallel worker processes or on a Dask cluster, a run log and a status table.

See ``docs/reconstruction.md`` (Sessions).
"""

from gaptrack.session.cache import Manifest, file_digest, stage_key
from gaptrack.session.executor import plan_workers, run_tasks
from gaptrack.session.run import reconstruct_session, session_calibration
from gaptrack.session.stages import TrialReport, TrialTask, find_videos, run_trial, write_trial

__all__ = ["Manifest", "TrialReport", "TrialTask", "file_digest", "find_videos",
           "plan_workers", "reconstruct_session", "run_tasks", "run_trial",
           "session_calibration", "stage_key", "write_trial"]
