"""Scene builders and fixtures shared by the tests and the benchmarks.

Modules here are plain helpers, never test modules: tests and benchmarks import from
``tests.helpers`` and never from one another's ``test_*`` modules (tests/test_suite_layout.py
checks that).
"""
