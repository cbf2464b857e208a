"""Printed markers (OpenCV's ArUco dictionaries): what the built-in scene paints on its table
and what the measure stage looks for in the photos share these."""

from __future__ import annotations

from pipeline.artifacts import InputError


def aruco_dictionary(bits: int, n_ids: int):
    """``(name, dictionary)``: the smallest predefined ``bits`` x ``bits`` ArUco dictionary of
    OpenCV with at least ``n_ids`` markers (the smaller ones are the first codes of the larger
    ones, so a board's markers read the same in any of them)."""
    import cv2

    for size in (50, 100, 250, 1000):
        if size >= n_ids:
            name = f"DICT_{bits}X{bits}_{size}"
            return name, cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    raise InputError(f"marker: a board of {n_ids} markers needs more than 1000 ids")
