"""Copies a bag, giving its clouds a Velodyne-style per-point `time` field (end-to-end tests of ~deskew).

    /usr/bin/python3 add_point_times.py IN.bag OUT.bag --summary S.json [--sweep 0.09]
        [--without-time 8,9] [--bad-datatype 7] [--nan-times 10] [--some-nan 11]

Run with Debian's python3 (rosbag). Every cloud gets a float32 field `time` after its other
fields: seconds relative to the stamp, from -sweep (azimuth -180 degrees) to 0 (+180), as
velodyne_pointcloud stamps a sweep at its end. The sweep is 0.09 s rather than a 10 Hz sensor's
0.1 s so that the first point time of scan k lies strictly after scan k-1's tf, whatever the
rounding to nanoseconds. Options spoil chosen scans to provoke each reason a scan runs
un-deskewed: --without-time (the field is left out), --bad-datatype (declared int16),
--nan-times (every time NaN); --some-nan gives every 100th point of those scans a NaN time (the
node counts them as points without time). /clock and /tf are copied as they are. The summary
lists, per scan, the points and the NaN times written.
"""
import argparse
import json
import math
import struct

import rosbag
from sensor_msgs.msg import PointField


def indices(text):
    return {int(v) for v in text.split(",") if v.strip()} if text else set()


def with_times(msg, sweep, datatype, nan_every):
    """The cloud with a float32 `time` field appended to each point; returns (cloud, NaN times)."""
    offsets = {f.name: f.offset for f in msg.fields}
    step, n = msg.point_step, msg.width * msg.height
    data = bytes(msg.data)
    out = bytearray()
    nans = 0
    for k in range(n):
        point = data[k * step:(k + 1) * step]
        x, y = struct.unpack_from("<ff", point, offsets["x"])
        if nan_every and k % nan_every == 0:
            t = math.nan
            nans += 1
        else:
            t = -sweep * (1.0 - (math.atan2(y, x) + math.pi) / (2 * math.pi))
        out += point + struct.pack("<f", t)
    field = PointField(name="time", offset=step, datatype=datatype, count=1)
    msg.fields = list(msg.fields) + [field]
    msg.point_step = step + 4
    msg.row_step = msg.point_step * msg.width
    msg.data = bytes(out)
    return msg, nans


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("inp")
    parser.add_argument("out")
    parser.add_argument("--summary", required=True)
    parser.add_argument("--points", default="/points")
    parser.add_argument("--sweep", type=float, default=0.09)
    parser.add_argument("--without-time", default="")
    parser.add_argument("--bad-datatype", default="")
    parser.add_argument("--nan-times", default="")
    parser.add_argument("--some-nan", default="")
    args = parser.parse_args()
    without, bad, all_nan, some_nan = (indices(v) for v in (args.without_time, args.bad_datatype, args.nan_times,
                                                            args.some_nan))
    scans = []
    with rosbag.Bag(args.out, "w") as out:
        for topic, msg, t in rosbag.Bag(args.inp).read_messages():
            if topic == args.points:
                k = len(scans)
                points = msg.width * msg.height
                nans = 0
                if k not in without:
                    datatype = PointField.INT16 if k in bad else PointField.FLOAT32
                    nan_every = 1 if k in all_nan else 100 if k in some_nan else 0
                    msg, nans = with_times(msg, args.sweep, datatype, nan_every)
                scans.append({"points": points, "nan_times": nans})
            out.write(topic, msg, t)
    with open(args.summary, "w") as f:
        json.dump({"scans": scans}, f)


if __name__ == "__main__":
    main()
