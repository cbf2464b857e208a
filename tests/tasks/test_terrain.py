"""Elevation models: the GSI tile and GeoTIFF readers, the terrain mesh and its sampling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.artifacts import InputError
from tasks.core import terrain
from tasks.core.artifacts import TerrainModel
from tasks.core.geometry import cam_from_ypr, intrinsics
from tasks.core.raycast import RayCaster
from tasks.io import dem
from tests.conftest import DATA, needs_data


def _gsi_bytes(h_m: float) -> tuple[int, int, int]:
    x = int(round(h_m * 100)) % (1 << 24)
    return (x >> 16) & 255, (x >> 8) & 255, x & 255


def test_gsi_tile_decodes_heights_negative_heights_and_no_data(tmp_path):
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, 0] = _gsi_bytes(1234.56)
    rgb[0, 1] = _gsi_bytes(-5.0)
    rgb[0, 2] = (128, 0, 0)  # 2^23: no data
    rgb[1, :] = _gsi_bytes(0.01)
    path = tmp_path / "tile.png"
    cv2.imwrite(str(path), rgb[..., ::-1])
    t = dem.read_gsi_png(path, spacing_m=4.0, origin_xy=(100.0, 200.0))
    h = t.height_m
    assert h[0, 0] == pytest.approx(1234.56) and h[0, 1] == pytest.approx(-5.0)
    assert np.isnan(h[0, 2]) and np.allclose(h[1], 0.01)
    assert t.spacing_m == 4.0 and t.origin_xy == [100.0, 200.0]
    with pytest.raises(InputError, match="tile.png: give the tile's ground spacing"):
        dem.read_gsi_png(path, spacing_m=0)
    cv2.imwrite(str(path), np.full((4, 4, 3), (0, 0, 128), np.uint8))
    with pytest.raises(InputError, match="every pixel is 'no data'"):
        dem.read_gsi_png(path, spacing_m=4.0)


@needs_data("gsi_dem")
def test_the_real_gsi_tile_reads_as_land_and_sea():
    t = dem.read_gsi_png(
        DATA / "gsi_dem" / "altitude.png", 3.9, colour_path=DATA / "gsi_dem" / "color.jpg"
    )
    h = t.height_m
    land = np.isfinite(h)
    assert h.shape == (256, 256) and t.colour.shape == (256, 256, 3)
    assert 0.05 < (~land).mean() < 0.5  # the sea is no data
    assert 0 < np.nanmin(h) < np.nanmax(h) < 100  # coastal lowland: 11.4 to 24.4 m
    assert np.nanmax(h) - np.nanmin(h) > 5


def test_geotiff_gives_heights_spacing_and_origin(tmp_path):
    import rasterio
    from affine import Affine

    z = np.arange(12, dtype=np.float32).reshape(3, 4) * 10.0
    z[2, 3] = -9999.0
    path = tmp_path / "dem.tif"
    with rasterio.open(
        path, "w", driver="GTiff", height=3, width=4, count=1, dtype="float32",
        transform=Affine(2.0, 0.0, 5000.0, 0.0, -2.0, 8000.0), nodata=-9999.0,
    ) as ds:  # fmt: skip
        ds.write(z, 1)
    t = dem.read_geotiff(path)
    assert t.spacing_m == 2.0 and t.origin_xy == [5001.0, 7999.0]  # the top-left centre
    assert np.isnan(t.height_m[2, 3]) and t.height_m[1, 2] == 60.0
    with pytest.raises(InputError, match="nothing.tif: no such elevation model"):
        dem.read_geotiff(tmp_path / "nothing.tif")


def test_terrain_mesh_faces_up_and_ray_casting_gives_the_height():
    # a plane sloping up to the north: z = 100 + 0.1 y, 10 m cells, one cell without data
    xx, yy = np.meshgrid(np.arange(20) * 10.0, 500.0 - np.arange(30) * 10.0)
    z = 100.0 + 0.1 * yy
    z[5, 5] = np.nan
    t = TerrainModel(height_m=z, spacing_m=10.0, origin_xy=[0.0, 500.0])
    V, F = terrain.terrain_mesh(t)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(n[:, 2] > 0)
    assert len(F) == 2 * (19 * 29 - 4)  # the four squares around the missing cell dropped
    # a camera 50 m above (95, 255) looking straight down sees the terrain 50 m below
    c = RayCaster(V, F)
    eye = np.array([95.0, 255.0, 100.0 + 0.1 * 255.0 + 50.0])
    pose = cam_from_ypr(eye, 0.0, -np.pi / 2 + 1e-9, 0.0)
    zbuf, _, _ = c.cast(intrinsics(100, 100, 50, 50), pose, 101, 101)
    assert zbuf[50, 50] == pytest.approx(50.0, abs=1e-3)
    assert terrain.sample_height(t, np.array([95.0]), np.array([255.0]))[0] == pytest.approx(
        100.0 + 25.5
    )


def test_refine_keeps_the_coarse_shape_and_adds_bounded_detail():
    rng = np.random.default_rng(0)
    z = cv2.resize(rng.uniform(0, 200, (6, 6)), (33, 33), interpolation=cv2.INTER_CUBIC)
    t = TerrainModel(height_m=z, spacing_m=40.0, origin_xy=[0.0, 0.0])
    fine = terrain.refine(t, 4, detail_m=3.0, seed=1)
    assert fine.height_m.shape == (129, 129) and fine.spacing_m == 10.0
    assert np.allclose(fine.height_m[::4, ::4], z, atol=3.5)  # the coarse cells stay
    d = fine.height_m[::4, ::4] - z
    assert np.abs(fine.height_m - np.repeat(np.repeat(z, 4, 0), 4, 1)[:129, :129]).max() > 1
    assert np.abs(d).max() <= 3.0 + 1e-9
