"""Test session setup: ``gcs`` is imported first, so that its one-BLAS-thread setting
(gcs/__init__.py) holds before any test module loads numpy."""

import gcs  # noqa: F401
