"""Which part of the city makes the shipped `ours` leave its lane (session 11).

    python docs/policy/experiments/urban_ablation.py [--parked-cars | --no-parked-cars] [--walls | --no-walls]
        [--parking-strip | --no-parking-strip] [--scenario USDDC] [--trials 16]

Drives the shipped policy on the model-selection seeds of a city row with parts of DriveWorld's street
removed while the world is generated: the parked cars, the building facades ("walls"), and the
asphalt parking strip between the lane edge and the kerb (without it the sidewalk starts at the lane
edge, as the gravel shoulder does on a rural road). An experiment, not part of the package: it patches
`da_engine.world.layout` in this process only.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
import torch

import da_engine.world.layout as layout
from da_engine.policy.select import select
from da_engine.world import catalog


def patch_layout(parked_cars: bool, walls: bool, parking_strip: bool) -> None:
    car_types = {int(i) for i in layout._types(catalog.CAR_TYPES["train"] + catalog.CAR_TYPES["heldout"])}
    add, urban = layout._PropList.add, layout._urban

    def add_without_cars(self: Any, s: Any, d: Any, ptype: Any, scale: float = 1.0) -> None:
        types = np.atleast_1d(np.asarray(ptype))
        if types.size and all(int(t) in car_types for t in types.ravel()):
            return  # only the parking slots add cars alone; obstacles are placed elsewhere
        add(self, s, d, ptype, scale)

    def ablated_urban(*args: Any) -> Any:
        cross, facades = urban(*args)
        if not walls:
            facades = [[], []]
        if not parking_strip:
            bounds = cross["bounds"].copy()
            bounds[:, 1] = bounds[:, 0] + 0.01
            cross["bounds"] = bounds
        return cross, facades

    if not parked_cars:
        layout._PropList.add = add_without_cars
    layout._urban = ablated_urban


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for part in ("parked-cars", "walls", "parking-strip"):
        parser.add_argument(f"--{part}", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--scenario", default="USDDC")
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    patch_layout(args.parked_cars, args.walls, args.parking_strip)
    result = select("ours", args.scenario, args.trials)
    parts = {"parked_cars": args.parked_cars, "walls": args.walls, "parking_strip": args.parking_strip}
    print(json.dumps({**parts, **result}))


if __name__ == "__main__":
    main()
