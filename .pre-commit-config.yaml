# `pip install pre-commit && pre-commit install`: ruff's lint and formatter on every commit, the
# same checks as `make test` (which also lints the notebooks).
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        files: ^(src|tests|benchmarks|optimise|calibration|notebooks)/
      - id: ruff-format
        files: ^(src|tests|benchmarks|optimise|calibration)/
        types_or: [python]
