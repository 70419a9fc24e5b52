"""Regression tests of the shipped checkpoint (closed loop, in a TorchRL collector) and of what an
evaluation recording holds. Re-record the stored behaviour on purpose with
``python -m tests.regression.record`` (see ``tests/regression/shipped.py``)."""
