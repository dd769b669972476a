"""`make demo`: the main job on an embedded default, sized for a CPU.

Trains the tiny PanoVLA (`debug` config) on its synthetic set and prints the falling loss.
"""

from __future__ import annotations

import sys

from experiments import train


def main() -> int:
    return train.main(["--config", "debug", "overwrite=true", "checkpoint_dir=runs/demo"])


if __name__ == "__main__":
    sys.exit(main())
