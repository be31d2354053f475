"""The KITTI raw tracklet XML: parsing the devkit's format, boxes at a frame, the writer, errors."""

from __future__ import annotations

import math

import pytest
import torch

from fuseseg.data.boxes import label_points
from fuseseg.data.tracklets import Tracklet, boxes_at_frame, parse_tracklets, read_tracklets, write_tracklets

# Abridged from a KITTI raw drive's tracklet_labels.xml (the devkit's boost serialisation, tabs and all).
KITTI_XML = """<?xml version="1.0" encoding="UTF-8" standalone="yes" ?>
<!DOCTYPE boost_serialization>
<boost_serialization signature="serialization::archive" version="9">
<tracklets class_id="0" tracking_level="0" version="0">
	<count>2</count>
	<item_version>1</item_version>
	<item class_id="1" tracking_level="0" version="1">
		<objectType>Car</objectType>
		<h>1.5</h>
		<w>1.6</w>
		<l>4.0</l>
		<first_frame>3</first_frame>
		<poses class_id="2" tracking_level="0" version="0">
			<count>2</count>
			<item_version>2</item_version>
			<item class_id="3" tracking_level="0" version="2">
				<tx>10.0</tx>
				<ty>2.0</ty>
				<tz>-1.7</tz>
				<rx>0.000000</rx>
				<ry>0.000000</ry>
				<rz>1.5707963267948966</rz>
				<state>1</state>
				<occlusion>0</occlusion>
				<occlusion_kf>0</occlusion_kf>
				<truncation>0</truncation>
				<amt_occlusion>0.0</amt_occlusion>
				<amt_occlusion_kf>-1</amt_occlusion_kf>
				<amt_border_l>0.0</amt_border_l>
				<amt_border_r>0.0</amt_border_r>
				<amt_border_kf>-1</amt_border_kf>
			</item>
			<item>
				<tx>11.0</tx>
				<ty>2.0</ty>
				<tz>-1.7</tz>
				<rx>0.0</rx>
				<ry>0.0</ry>
				<rz>1.5707963267948966</rz>
				<state>2</state>
				<occlusion>0</occlusion>
				<occlusion_kf>0</occlusion_kf>
				<truncation>2</truncation>
				<amt_occlusion>0.0</amt_occlusion>
				<amt_occlusion_kf>-1</amt_occlusion_kf>
				<amt_border_l>0.0</amt_border_l>
				<amt_border_r>0.0</amt_border_r>
				<amt_border_kf>-1</amt_border_kf>
			</item>
		</poses>
		<finished>1</finished>
	</item>
	<item>
		<objectType>Pedestrian</objectType>
		<h>1.8</h>
		<w>0.6</w>
		<l>0.8</l>
		<first_frame>0</first_frame>
		<poses class_id="2" tracking_level="0" version="0">
			<count>1</count>
			<item_version>2</item_version>
			<item>
				<tx>5.0</tx><ty>-1.0</ty><tz>-1.7</tz><rx>0</rx><ry>0</ry><rz>0</rz>
				<state>1</state><occlusion>0</occlusion><occlusion_kf>0</occlusion_kf><truncation>0</truncation>
			</item>
		</poses>
		<finished>1</finished>
	</item>
</tracklets>
</boost_serialization>
"""


class TestParse:
    def test_fields(self) -> None:
        car, ped = parse_tracklets(KITTI_XML)
        assert car.object_type == "Car" and car.size == (1.5, 1.6, 4.0) and car.first_frame == 3
        assert car.poses.shape == (2, 6) and car.poses.dtype == torch.float64
        assert car.poses[1, 0].item() == 11.0
        assert ped.object_type == "Pedestrian" and ped.poses.shape == (1, 6)

    def test_frames_covered(self) -> None:
        car, ped = parse_tracklets(KITTI_XML)
        assert car.pose_at(2) is None and car.pose_at(3) is not None and car.pose_at(5) is None
        assert boxes_at_frame([car, ped], 0).types == ("Pedestrian",)
        assert boxes_at_frame([car, ped], 4).types == ("Car",)
        assert len(boxes_at_frame([car, ped], 9)) == 0

    def test_box_geometry_bottom_centre_and_yaw(self) -> None:
        car, _ = parse_tracklets(KITTI_XML)
        boxes = boxes_at_frame([car], 3)  # centre (10, 2), bottom z -1.7, length 4 along y after rz = 90 deg
        pts = torch.tensor(
            [
                [10.0, 3.9, -1.0, 0.0],  # along the length: inside
                [11.0, 2.0, -1.0, 0.0],  # 1.0 across the width (half 0.8): outside
                [10.0, 2.0, -1.75, 0.0],  # below the bottom face
                [10.0, 2.0, -0.25, 0.0],  # just under the top face (-1.7 + 1.5)
                [10.0, 2.0, -0.15, 0.0],  # above it
            ]
        )
        assert label_points(pts, boxes).tolist() == [1, 0, 0, 1, 0]
        assert boxes.size[0].tolist() == [4.0, 1.6, 1.5]

    def test_writer_round_trip(self, tmp_path) -> None:
        tracklets = [
            Tracklet("Cyclist", (1.7, 0.6, 1.9), 7, torch.tensor([[1.0, 2.0, -1.5, 0.0, 0.0, 0.3]] * 3).double()),
            Tracklet("Van", (2.1, 1.9, 5.0), 0, torch.tensor([[20.0, -3.0, -1.6, 0.0, 0.0, -math.pi]]).double()),
        ]
        write_tracklets(tmp_path / "tracklet_labels.xml", tracklets)
        back = read_tracklets(tmp_path / "tracklet_labels.xml")
        assert [t.object_type for t in back] == ["Cyclist", "Van"]
        assert [t.first_frame for t in back] == [7, 0] and back[0].size == (1.7, 0.6, 1.9)
        assert all(torch.equal(a.poses, b.poses) for a, b in zip(tracklets, back))


class TestErrors:
    def test_not_xml(self) -> None:
        with pytest.raises(ValueError, match=r"t\.xml: not valid XML"):
            parse_tracklets("<tracklets><count>", source="t.xml")

    def test_missing_element(self) -> None:
        broken = KITTI_XML.replace("<h>1.8</h>", "")
        with pytest.raises(ValueError, match=r"tracklet 1: missing <h>"):
            parse_tracklets(broken)

    def test_count_mismatch(self) -> None:
        with pytest.raises(ValueError, match="says 3 tracklets but 2"):
            parse_tracklets(
                KITTI_XML.replace("<count>2</count>\n\t<item_version>1", "<count>3</count>\n\t<item_version>1")
            )

    def test_bad_number(self) -> None:
        with pytest.raises(ValueError, match=r"pose 0: <tx> must hold a number"):
            parse_tracklets(KITTI_XML.replace("<tx>5.0</tx>", "<tx>five</tx>"))

    def test_missing_file(self, tmp_path) -> None:
        with pytest.raises(FileNotFoundError, match=r"tracklet_labels\.xml"):
            read_tracklets(tmp_path / "tracklet_labels.xml")

    @pytest.mark.parametrize("size", ["nan", "-1.8", "0", "inf"])
    def test_bad_size_names_the_tracklet(self, size: str) -> None:
        with pytest.raises(ValueError, match=r"t\.xml, tracklet 1: box size \(h, w, l\) must be finite and > 0"):
            parse_tracklets(KITTI_XML.replace("<h>1.8</h>", f"<h>{size}</h>"), source="t.xml")

    def test_non_finite_pose_names_the_pose(self) -> None:
        with pytest.raises(ValueError, match=r"t\.xml, tracklet \d, pose 0: .* must be finite"):
            parse_tracklets(KITTI_XML.replace("<tx>5.0</tx>", "<tx>nan</tx>"), source="t.xml")
