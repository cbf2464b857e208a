"""Stages: one module per stage, pure functions over numpy arrays and artifacts.

Each module also declares, as plain data, its config schemas (``CONFIGS``) and a planner per
implementation that says which tasks it needs; the engine (``pipeline``) does the rest.
"""
