import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see fmus/__init__.py

from orchestrator.cli import console_main  # noqa: E402

console_main()
