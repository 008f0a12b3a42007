#!/usr/bin/env python3
"""Writes the MCAP fixtures of tests/ingest.rs and tests/ingest_http.rs with the real Python writers.

    python3 tests/data/make_mcap_fixtures.py OUT_DIR

Needs: mcap, mcap-ros2-support, mcap-protobuf-support, foxglove-schemas-protobuf, numpy, pillow.
Every image topic has FRAMES messages at 10 Hz (log time 1 s + i * 100 ms) showing the same
FRAMES seeded pictures (H x W = 40 x 48), also written as OUT_DIR/frame_{i}.png, so that the
lossless encodings (PNG, raw rgb8/bgr8) must give the embeddings of those files.
large_frames.mcap holds LARGE_FRAMES larger JPEG pictures (LARGE_H x LARGE_W, also written as
OUT_DIR/large_{i}.png) for the thumbnail tests.
"""
import base64
import io
import json
import os
import sys

import numpy as np
from PIL import Image
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

FRAMES = 10
H, W = 40, 48
LARGE_FRAMES = 4
LARGE_H, LARGE_W = 150, 240
EMB_DIM = 6

TIME_MSG = "int32 sec\nuint32 nanosec\n"
HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"
COMPRESSED_MSGDEF = (
    "std_msgs/Header header\nstring format\nuint8[] data\n"
    + SEP + "MSG: std_msgs/Header\n" + HEADER_MSG
    + SEP + "MSG: builtin_interfaces/Time\n" + TIME_MSG
)
IMAGE_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
    + SEP + "MSG: std_msgs/Header\n" + HEADER_MSG
    + SEP + "MSG: builtin_interfaces/Time\n" + TIME_MSG
)
FLOAT32_ARRAY_MSGDEF = (
    "MultiArrayLayout layout\nfloat32[] data\n"
    + SEP + "MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset\n"
    + SEP + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n"
)
FOXGLOVE_JSON_SCHEMA = json.dumps({
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}).encode()


def log_time(i):
    return 1_000_000_000 + i * 100_000_000


def stamp(i):
    t = log_time(i)
    return {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}


def picture(i, h=H, w=W):
    """A smooth seeded picture that changes from frame to frame (uint8 h x w x 3)."""
    rng = np.random.default_rng(100 + i)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    base = np.stack([
        128 + 100 * np.sin(x / (5 + i) + i),
        128 + 100 * np.cos(y / (4 + 0.5 * i)),
        128 + 60 * np.sin((x + y) / 7.0 - i),
    ], axis=-1)
    return np.clip(base + rng.normal(0, 12, size=base.shape), 0, 255).astype(np.uint8)


def encoded(i, fmt):
    buf = io.BytesIO()
    Image.fromarray(picture(i)).save(buf, format={"png": "PNG", "jpeg": "JPEG"}[fmt], quality=95)
    return buf.getvalue()


def write_json_topic(w, topic, schema_name, schema_data, messages):
    schema = w.register_schema(name=schema_name, encoding="jsonschema", data=schema_data)
    channel = w.register_channel(topic=topic, message_encoding="json", schema_id=schema)
    for i, msg in enumerate(messages):
        t = log_time(i)
        w.add_message(channel, log_time=t, publish_time=t, data=json.dumps(msg).encode(), sequence=i)


def joints():
    return [{"position": [0.1 * i, -0.2 * i]} for i in range(FRAMES)]


def foxglove_json_images(bad_index=None):
    out = []
    for i in range(FRAMES):
        data = b"this is not an image" if i == bad_index else encoded(i, "png")
        t = stamp(i)
        out.append({"timestamp": {"sec": t["sec"], "nsec": t["nanosec"]}, "frame_id": "cam",
                    "data": base64.b64encode(data).decode(), "format": "png"})
    return out


def plain_mcap(path, body, metadata=None):
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="urvc tests")
        body(w)
        if metadata:
            w.add_metadata("urvc", metadata)
        w.finish()


def raw_image(i, encoding, pad=0, short=0):
    rgb = picture(i)
    if encoding == "bgr8":
        px = rgb[:, :, ::-1]
    elif encoding == "mono8":
        px = rgb[:, :, :1]
    else:
        px = rgb
    step = W * px.shape[2] + pad
    rows = np.zeros((H, step), dtype=np.uint8)
    rows[:, : W * px.shape[2]] = px.reshape(H, -1)
    data = rows.tobytes()
    if short:
        data = data[:-short]
    return {"header": {"stamp": stamp(i), "frame_id": "cam"}, "height": H, "width": W,
            "encoding": encoding, "is_bigendian": 0, "step": step, "data": data}


def embedding(i):
    v = np.cos(np.arange(EMB_DIM) * 0.7 + i * 0.3) + 0.1 * i
    return [float(x) for x in v.astype(np.float32)]


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    for i in range(FRAMES):
        Image.fromarray(picture(i)).save(os.path.join(out, f"frame_{i}.png"))

    # foxglove.CompressedImage, JSON encoding, PNG; a non-image topic first; urvc metadata.
    plain_mcap(os.path.join(out, "foxglove_json.mcap"), lambda w: (
        write_json_topic(w, "/joint_states", "urvc_test.Joints", b"{}", joints()),
        write_json_topic(w, "/camera", "foxglove.CompressedImage", FOXGLOVE_JSON_SCHEMA, foxglove_json_images()),
    ), metadata={"urvc.episode_id": "fox-json-1", "urvc.task": "fold"})

    # foxglove.CompressedImage, protobuf encoding, PNG.
    with open(os.path.join(out, "foxglove_protobuf.mcap"), "wb") as f:
        w = ProtobufWriter(f)
        for i in range(FRAMES):
            msg = CompressedImage(frame_id="cam", data=encoded(i, "png"), format="png")
            msg.timestamp.FromNanoseconds(log_time(i))
            w.write_message("/camera", msg, log_time=log_time(i), publish_time=log_time(i))
        w.finish()

    # ROS 2 sensor_msgs/msg/CompressedImage (CDR), JPEG.
    with open(os.path.join(out, "ros2_compressed.mcap"), "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
        for i in range(FRAMES):
            msg = {"header": {"stamp": stamp(i), "frame_id": "cam"}, "format": "jpeg", "data": encoded(i, "jpeg")}
            w.write_message("/camera/compressed", schema, msg, log_time=log_time(i), publish_time=log_time(i))
        w.finish()

    # ROS 2 sensor_msgs/msg/Image (CDR), raw: rgb8 with padded rows, bgr8, mono8.
    with open(os.path.join(out, "ros2_raw.mcap"), "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        for i in range(FRAMES):
            for topic, enc, pad in [("/cam_rgb", "rgb8", 4), ("/cam_bgr", "bgr8", 0), ("/cam_mono", "mono8", 0)]:
                w.write_message(topic, schema, raw_image(i, enc, pad), log_time=log_time(i), publish_time=log_time(i))
        w.finish()

    # Embeddings already in the recording: std_msgs/msg/Float32MultiArray beside a camera.
    with open(os.path.join(out, "ros2_embeddings.mcap"), "wb") as f:
        w = Ros2Writer(f)
        image = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        floats = w.register_msgdef("std_msgs/msg/Float32MultiArray", FLOAT32_ARRAY_MSGDEF)
        for i in range(FRAMES):
            w.write_message("/cam_rgb", image, raw_image(i, "rgb8"), log_time=log_time(i), publish_time=log_time(i))
            msg = {"layout": {"dim": [{"label": "x", "size": EMB_DIM, "stride": EMB_DIM}], "data_offset": 0},
                   "data": embedding(i)}
            w.write_message("/embedding", floats, msg, log_time=log_time(i), publish_time=log_time(i))
        w.finish()

    # Embeddings as JSON {"data": [...]}.
    plain_mcap(os.path.join(out, "json_embeddings.mcap"), lambda w: write_json_topic(
        w, "/embedding", "urvc_test.Embedding", b"{}", [{"data": embedding(i)} for i in range(FRAMES)]))

    # Larger JPEG frames (foxglove protobuf) for thumbnails that are downscaled.
    with open(os.path.join(out, "large_frames.mcap"), "wb") as f:
        w = ProtobufWriter(f)
        for i in range(LARGE_FRAMES):
            pic = picture(i, LARGE_H, LARGE_W)
            Image.fromarray(pic).save(os.path.join(out, f"large_{i}.png"))
            buf = io.BytesIO()
            Image.fromarray(pic).save(buf, format="JPEG", quality=95)
            msg = CompressedImage(frame_id="cam", data=buf.getvalue(), format="jpeg")
            msg.timestamp.FromNanoseconds(log_time(i))
            w.write_message("/camera", msg, log_time=log_time(i), publish_time=log_time(i))
        w.finish()

    # Bad inputs.
    plain_mcap(os.path.join(out, "no_image.mcap"),
               lambda w: write_json_topic(w, "/joint_states", "urvc_test.Joints", b"{}", joints()))
    plain_mcap(os.path.join(out, "undecodable.mcap"), lambda w: write_json_topic(
        w, "/camera", "foxglove.CompressedImage", FOXGLOVE_JSON_SCHEMA, foxglove_json_images(bad_index=4)))
    with open(os.path.join(out, "raw_wrong_size.mcap"), "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        for i in range(FRAMES):
            msg = raw_image(i, "rgb8", short=7 if i == 6 else 0)
            w.write_message("/cam_rgb", schema, msg, log_time=log_time(i), publish_time=log_time(i))
        w.finish()


if __name__ == "__main__":
    main()
