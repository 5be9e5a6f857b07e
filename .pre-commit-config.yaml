# pre-commit install: ruff (lint and format) and mypy on every commit, as .ci/run checks them
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy src
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
