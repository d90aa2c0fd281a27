import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "envs"))
os.environ["PYTHONPATH"] = os.pathsep.join([os.path.join(HERE, "envs"), os.environ.get("PYTHONPATH", "")])

# Tiny networks and budgets: the command line and the trainer are exercised end to end in seconds.
TINY_ARGS = [
    "--actor-hidden",
    "32,32",
    "--time-hidden",
    "16,16",
    "--fourier-features",
    "8",
    "--critic-hidden",
    "32,32",
    "--rnd-hidden",
    "32",
    "--rnd-embed",
    "8",
    "--batch-size",
    "16",
    "--qne-candidates",
    "8",
    "--logprob-samples",
    "3",
    "--logprob-steps",
    "4",
    "--diffusion-steps",
    "5",
    "--start-steps",
    "50",
    "--eval-every",
    "100",
    "--eval-episodes",
    "2",
    "--eval-candidates",
    "3",
    "--log-every",
    "50",
    "--checkpoint-every",
    "100",
    "--no-progress",
]


def tb_events(run_dir):
    """Every event in a run's TensorBoard files (TFRecord framing parsed with tensorboardX's protobufs)."""
    import struct
    from pathlib import Path

    from tensorboardX.proto import event_pb2

    for f in (Path(run_dir) / "tb").glob("events.out.tfevents.*"):
        data, i = f.read_bytes(), 0
        while i + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            yield event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
