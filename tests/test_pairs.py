import numpy as np

from kitti.stats import dataset_stats
from models.pairs import match_pairs


def test_circle_rule_blocks_centre_inside():
    centers = [[0, 0], [10, 0], [5, 1]]  # the third lies inside the circle of the first two
    pairs = match_pairs(centers, [0, 0, 0])
    assert {tuple(p) for p in pairs} == {(0, 2), (1, 2)}


def test_other_class_does_not_pair_or_block():
    centers = [[0, 0], [10, 0], [5, 1]]
    assert match_pairs(centers, [0, 0, 1]).tolist() == [[0, 1]]


def test_point_on_circle_does_not_block_and_degenerate_inputs():
    assert match_pairs([[0, 0], [10, 0], [5, 5]], [0, 0, 0]).tolist() == [[0, 1], [0, 2], [1, 2]]
    assert match_pairs(np.zeros((0, 2)), []).shape == (0, 2)
    assert match_pairs([[1, 1]], [0]).shape == (0, 2)
    assert match_pairs([[1, 1], [1, 1]], [0, 0]).shape == (0, 2)  # duplicate centres


def test_table1_on_real_train_split(kitti_root):
    stats = dataset_stats(kitti_root, "train", progress=False)
    assert dict(stats.objects) == {"Car": 14357, "Pedestrian": 2207, "Cyclist": 734}
    # Paper Table 1: pairs 11110 / 1187 / 219, paired objects 13620 / 1614 / 371.
    assert (stats.pairs["Car"], stats.paired_objects["Car"]) == (11311, 13637)
    assert (stats.pairs["Pedestrian"], stats.paired_objects["Pedestrian"]) == (1292, 1635)
    assert (stats.pairs["Cyclist"], stats.paired_objects["Cyclist"]) == (222, 371)
    for name, paper in {"Car": 11110, "Pedestrian": 1187, "Cyclist": 219}.items():
        assert abs(stats.pairs[name] - paper) / paper < 0.1
