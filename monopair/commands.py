"""Handlers of the torch-free subcommands (the torch ones live in models.train/export)."""

from __future__ import annotations

import argparse


def stats(args: argparse.Namespace) -> int:
    from kitti.stats import dataset_stats

    print(dataset_stats(args.data, args.split).table())
    return 0
