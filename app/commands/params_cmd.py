"""``microneuro params``: show or check device and plant parameter files."""

from __future__ import annotations

import argparse
import dataclasses

from robot.params import load
from robot.plant.config import load_plant_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="show or check device / plant parameter files")
    p.add_argument("--params", help="device parameter TOML (default: the shipped defaults)")
    p.add_argument("--plant", help="plant-effect TOML (default: the shipped defaults)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = load(args.params)
    plant = load_plant_config(args.plant)
    print(f"device parameters ({params.source}), SI units:")
    for f in dataclasses.fields(params):
        print(f"  {f.name} = {getattr(params, f.name)}")
    print("plant effects:")
    for section, values in plant.model_dump().items():
        print(f"  {section} = {values}")
    print("ok")
    return 0
