"""``mipstereo bag-info BAG``: a bag's topics by type, and what topic discovery would pick."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", metavar="BAG",
                        help="a ROS 1 .bag, a .mcap file or a ROS 2 bag folder, optionally with ?left=TOPIC&... "
                             "(the topics given are kept, the others discovered)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mipstereo.data import rosbag
    from mipstereo.sources import split_bag_spec

    path, options = split_bag_spec(args.bag) if "?" in args.bag and not Path(args.bag).exists() \
        else (Path(args.bag), {})
    topics = rosbag.list_topics(path)
    width = max([len("TOPIC"), *(len(t.topic) for t in topics)])
    type_width = max([len("TYPE"), *(len(t.msgtype) for t in topics)])
    print(f"{'TOPIC':<{width}}  {'TYPE':<{type_width}}  MESSAGES")
    for t in topics:
        print(f"{t.topic:<{width}}  {t.msgtype:<{type_width}}  {t.count}")
    given = rosbag.BagTopics(**{k: options[k] for k in ("left", "right", "imu", "left_info", "right_info",
                                                           "disparity") if k in options})
    picked = rosbag.discover(topics, given)
    print("discovery picks: " + ", ".join(f"{name} {getattr(picked, name) or '(none)'}"
                                          for name in ("left", "right", "imu", "left_info", "right_info",
                                                       "disparity")))
    if picked.left_info is None or picked.right_info is None:
        print("no CameraInfo for the pair: give the calibration with ?calib=DIR (a EuRoC mav0 folder or a calib.yaml)")
    return 0
