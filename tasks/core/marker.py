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


def charuco_board(
    squares_x: int,
    squares_y: int,
    square_m: float,
    marker_m: float,
    bits: int,
    legacy: bool = False,
):
    """``(dictionary name, CharucoBoard, dictionary)``: OpenCV's ChArUco board of
    ``squares_x`` x ``squares_y`` chessboard squares of side ``square_m`` with ArUco markers
    of side ``marker_m`` (metres) from the smallest ``bits`` x ``bits`` dictionary holding its
    markers (:func:`aruco_dictionary`); ``legacy``: OpenCV's pattern before 4.6 (a marker in
    the top-left square)."""
    import cv2

    sx, sy = int(squares_x), int(squares_y)
    name, dictionary = aruco_dictionary(int(bits), sx * sy // 2)
    board = cv2.aruco.CharucoBoard((sx, sy), float(square_m), float(marker_m), dictionary)
    board.setLegacyPattern(bool(legacy))
    return name, board, dictionary
