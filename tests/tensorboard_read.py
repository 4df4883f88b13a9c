"""The Python half of tests/tensorboard.rs: reads every scalar of the event files in each folder
with TensorBoard's own reader (EventAccumulator, all points kept) and prints
{folder: {tag: [[step, value], ...]}} as JSON.

Usage: python tests/tensorboard_read.py DIR...
"""

import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main():
    out = {}
    for folder in sys.argv[1:]:
        acc = EventAccumulator(folder, size_guidance={"scalars": 0})
        acc.Reload()
        out[folder] = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
