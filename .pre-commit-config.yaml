# pre-commit (https://pre-commit.com): `pre-commit install` once, then every commit runs these on its files.
# The same checks as scripts/check.sh, minus the tests; the tool versions match those the test extra installs.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
  - repo: https://github.com/pre-commit/mirrors-clang-format
    rev: v19.1.7
    hooks:
      - id: clang-format
        types_or: [c++, c]
  - repo: local
    hooks:
      - id: mypy
        name: mypy (the whole nbvh namespace, as scripts/check.sh runs it)
        entry: scripts/check_types.sh
        language: system
        pass_filenames: false
        types: [python]
