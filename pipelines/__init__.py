"""dcmik's experiment pipelines: the scripts behind `make bench` and `make paper`.

A package (not part of the installed ``dcmik_cli``): run its modules from the repository root as
``python -m pipelines.bench``, ``python -m pipelines.bench_report``, ``python -m pipelines.paper_report``
and so on, and import them as ``from pipelines import bench`` (pytest puts the root on ``sys.path``
through ``pythonpath = ["."]`` in pyproject.toml).
"""
