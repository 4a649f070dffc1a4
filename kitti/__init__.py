"""KITTI object-detection formats, dataset layout, statistics and the official-rules evaluator."""
