"""nbvh.worker.jobs: one compression job as the service runs it, in a process of its own.

``spec`` turns an API ``JobSpec`` into the engine's ``CompressConfig``; ``runner`` is the job process: it unpacks
the upload, runs the pipeline and reports JSON lines on a pipe of its own (``events``). ``process`` starts a job
process, fresh or forked from the warm fork server (``warm``), and turns its pipe and exit into the typed
``RunEvent``s of worker.proto, for both the embedded server and a distributed worker (``remote``, run as a
Celery task by ``celery_app``).
"""

from .spec import spec_to_config

__all__ = ["spec_to_config"]
