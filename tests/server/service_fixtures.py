"""Only for the modules that still import ``write_test_glb`` from here by putting this folder on ``sys.path``
(tests/worker/test_job_process.py, tests/worker/test_warm_runner.py, tests/client/test_jobs_cli.py): the service
tests' harness is ``tests.support`` now; import it from there, and delete this file once nothing uses it."""
from tests.support.assets import write_test_glb  # noqa: F401
