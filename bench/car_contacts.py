"""What each MJX step of car_goal1 / car_button1 collides: the geom pairs MJX checks in every substep, by
geom-type pair, and the contact slots they fill (MJX computes every slot of every pair every substep,
touching or not; C MuJoCo only the pairs whose bounding boxes overlap).

    python bench/car_contacts.py
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import mujoco
from mujoco.mjx._src import collision_driver

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere without installing

import envs_mjx  # noqa: E402
from envs_mjx.safetygym import car  # noqa: E402


def pair_table(name: str) -> tuple[dict[str, list[int]], int]:
    """{'box-box': [pairs, slots], ...} of one env's MJX model, and the total slot count of its data."""
    env = envs_mjx.make(name)
    model = env.mj_model
    table = collections.defaultdict(lambda: [0, 0])
    with car.c_plane_cylinder():
        for g1, g2, _ in collision_driver.geom_pairs(model):
            types = (model.geom_type[g1], model.geom_type[g2])
            label = "-".join(mujoco.mjtGeom(t).name.removeprefix("mjGEOM_").lower() for t in types)
            table[label][0] += 1
            table[label][1] += collision_driver._COLLISION_FUNC[types].ncon
    return dict(table), int(env._data0._impl.contact.dist.shape[0])


def main() -> int:
    print("| env | geom-type pair | pairs | contact slots |\n|---|---|---:|---:|")
    for name in ("car_goal1", "car_button1"):
        table, total = pair_table(name)
        for label, (pairs, slots) in sorted(table.items(), key=lambda kv: -kv[1][1]):
            print(f"| {name} | {label} | {pairs} | {slots} |")
        print(f"| {name} | all | {sum(p for p, _ in table.values())} | {total} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
