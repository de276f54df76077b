"""nbvh.worker.jobs: one compression job as the service runs it, in a process of its own.

``spec`` turns an API ``JobSpec`` into the engine's ``CompressConfig``; ``runner`` unpacks the upload, runs the
pipeline and reports events as JSON lines on a file descriptor the dispatcher reads (``events``).
"""
from .spec import SpecError, spec_key, spec_to_config

__all__ = ["SpecError", "spec_key", "spec_to_config"]
