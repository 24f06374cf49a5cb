"""One fresh process of the `startup` suite (bench/suite_startup.py): import each layer in turn, then
run `tessera render` of the scene given, timing every step; print the times (s) as one JSON line and
leave as the render commands do (renderer/runtime.py)."""

import json
import sys
import time

from renderer.runtime import exit_now, one_blas_thread


def main() -> None:
    steps = {}
    t = time.perf_counter()  # the probe's own imports above count as the interpreter's start

    def lap(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        steps[name] = now - t
        t = now

    import numpy  # noqa: F401
    lap("numpy")
    import pydantic.main  # noqa: F401
    lap("pydantic")
    import renderer.scene  # noqa: F401
    lap("scene")
    import renderer.cli
    import renderer.compile  # noqa: F401
    import renderer.render  # noqa: F401
    lap("renderer")
    import OpenImageIO  # noqa: F401
    lap("oiio")
    renderer.cli.main(["render", sys.argv[1], "-o", sys.argv[2], "-q", "--workers", "1"])
    lap("work")
    print(json.dumps(steps))


if __name__ == "__main__":
    one_blas_thread()  # as the `tessera` entry point does, before numpy
    main()
    exit_now(0)  # as the render commands leave
