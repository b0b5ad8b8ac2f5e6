# The same gates as .ci/run: ruff (rule set documented in pyproject.toml) and mypy
# on the package. Install with `pip install pre-commit && pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check olv2bench tests
        language: python
        additional_dependencies: ["ruff==0.17.7"]
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy olv2bench
        entry: mypy olv2bench
        language: python
        additional_dependencies: ["mypy==2.4.1", "numpy>=1.22", "pyarrow>=15"]
        pass_filenames: false
        types: [python]
