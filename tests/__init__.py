"""The test tree. A package only so that ``tests.support`` (the harnesses shared with ``bench/``) imports by one
name everywhere: pytest puts the repository root on ``sys.path`` for it, and the bench scripts do so themselves."""
