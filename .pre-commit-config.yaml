# The checks .ci/run makes, before each commit: `pre-commit install` once in the checkout.
# Local hooks run the pinned tools of the project's environment (pip install -e ".[all,dev]"),
# so the versions are constraints.txt's and no hook is fetched from the internet.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types: [python]
      - id: import-contracts
        name: lint-imports (layers and service independence)
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy (shared/ and services/)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
