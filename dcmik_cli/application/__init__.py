"""Application: what the front doors share: building an arm, a model, a plant, targets and
settings from a request and running the sharded solve (``service``), the Python API (``api``), the
paper's evaluation with its figures and report, the allocator's settings. The CLI (``dcmik_cli.cli``) is
the one layer above it."""
