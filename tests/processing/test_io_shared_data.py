"""Every real scan in shared/data loads with the point count MANIFEST.md documents."""

from __future__ import annotations

import numpy as np
import pytest

from processing.io import read_scan

#: File -> point count, from shared/data/MANIFEST.md (finite points for the
#: organised table scene).
MANIFEST_COUNTS = {
    "pcl/bun0.pcd": 397,
    "pcl/bun4.pcd": 361,
    "pcl/office1_keypoints.pcd": 1_318,
    "pcl/office2_keypoints.pcd": 1_123,
    "pcl/table_scene_mug_stereo_textured.pcd": 209_280,
    "pcl-data/samp11-utm.pcd": 38_010,
    "pcl-data/samp11-utm-ground.pcd": 21_786,
    "stanford-bunny/bun000.ply": 40_256,
    "stanford-bunny/bun045.ply": 40_097,
    "stanford-bunny/bun_zipper.ply": 35_947,
    "stanford-bunny/bun_zipper_res2.ply": 8_171,
    "pdal/autzen_trim.laz": 110_000,
    "pdal/lone-star.laz": 518_862,
    "pdal/sample_c.las": 14_408,
    "pdal/warsaw_small.las": 3_000,
    "pdal/1.2-with-color.las": 1_065,
    "pdal/las_with_several_extra_byte_bloc.laz": 697_721,
    "ahn-amsterdam/ahn_2386_9702.laz": 43_536,
    "ahn3-delft/ahn3_cropped_1.laz": 640_510,
    "ign-lidarhd/test_data_77060_627755_LA93_IGN69.laz": 83_518,
    "usgs-nebraska/file_with_both_wkt_and_geotiff_vlrs.las": 25_408,
    "e57-pye57/pumpAVisualReferenceImage.e57": 155_201,
}


@pytest.mark.parametrize("name", sorted(MANIFEST_COUNTS))
def test_shared_scan_loads_with_its_documented_count(shared_data, name):
    path = shared_data / name
    cloud = read_scan(path)
    assert len(cloud) == MANIFEST_COUNTS[name]
    assert cloud.name == path.stem and cloud.source == path
    assert np.isfinite(cloud.points).all()
    # Local frame: every layer is float32-safe for the viewport.
    assert np.abs(cloud.points).max() < 1e4


def test_every_point_cloud_file_in_shared_data_is_covered(shared_data):
    from processing.io import READ_EXTENSIONS

    # Text files in shared/data are a footprint table and a 4x4 matrix, not scans.
    found = {
        str(p.relative_to(shared_data))
        for p in shared_data.rglob("*")
        if p.suffix.lower() in READ_EXTENSIONS and p.suffix.lower() not in (".txt", ".csv")
    }
    assert found == set(MANIFEST_COUNTS)


def test_bunny_mesh_keeps_confidence_and_intensity(shared_data):
    cloud = read_scan(shared_data / "stanford-bunny/bun_zipper.ply")
    assert set(cloud.fields) == {"confidence", "intensity"}
    assert cloud.fields["confidence"].min() >= 0 and cloud.fields["confidence"].max() <= 1
