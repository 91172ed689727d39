"""Training data construction, dataset converters, training and open-loop evaluation.

May use `sim/` and `services/`; nothing under `services/` or `gateway/` imports it.
"""
