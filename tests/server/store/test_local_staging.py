"""The local blob store's staging folders when two replicas act on one job at once."""

import os
from pathlib import Path
from urllib.parse import urlparse

from nbvh.server.store.blobs import LocalBlobStore


def test_a_new_runs_staging_survives_the_old_runs_delete(tmp_path, monkeypatch):
    """Replica A deletes a lost run's staging (and the job's folder once empty) while replica B hands the next run
    its staging URL: B's mkdir -p can make the job folder just before A removes it. Seen as a FileNotFoundError in
    test_two_replicas_give_a_lost_run_one_successor; here the interleaving is forced."""
    store = LocalBlobStore(tmp_path)
    real_mkdir = os.mkdir
    raced = []

    def mkdir_then_lose_the_job_folder(path, mode=0o777, **kwargs):
        real_mkdir(path, mode, **kwargs)
        if Path(path).name == "job1" and not raced:
            raced.append(path)
            os.rmdir(path)  # what delete_staging("job1/run-1") does to the emptied folder, in between

    monkeypatch.setattr(os, "mkdir", mkdir_then_lose_the_job_folder)
    url = store.staging_url("job1/run-2/bundle.nbvh", 60)
    assert raced and Path(urlparse(url).path).parent.is_dir()
