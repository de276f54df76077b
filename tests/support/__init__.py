"""Harnesses shared by the tests and the benchmarks: processes on loopback in temporary folders.

* ``processes``: ``Child`` (a logged child process, stopped with its group), ``free_port``, ``MissingBinary``;
* ``backends``: Redis, MinIO and PostgreSQL servers, the distributed mode's backing services;
* ``service``: ``nbvh-server serve`` and ``nbvh-worker serve`` as child processes, ``fast_config`` for an
  in-process (embedded) ``BackgroundServer``;
* ``assets``, ``archives``: procedural GLBs, and the zip builders of the malformed-upload corpus;
* ``waiting``: polling until a condition holds.

Nothing here depends on pytest: a missing binary raises ``MissingBinary``, which the tests' fixtures
(``tests/conftest.py``) turn into a skip and the benchmarks into an error. Import as ``tests.support.<module>``:
pytest puts the repository root on ``sys.path`` (``tests`` is a package); a bench script inserts it itself.
"""
