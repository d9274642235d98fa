"""The grasp bench's scene in MuJoCo, for a side-by-side throughput figure.

The same hand (the SDH dimensions and motor gains of volgrasp's HandParams defaults),
the same 32-segment cylinder (r 2.5 cm, 20 cm, density 500), the same phases (settle
0.3 s, approach 0.5 s, close 0.6 s + 0.15 s, lift 15 cm in 1 s, hold 1 s) at the same
step (1/240 s) and the same success test (the object's centre moves less than 2 cm in
the palm's frame). MuJoCo keeps its default solver (Newton, up to 100 iterations);
volgrasp's rapier world uses 4 solver iterations. One thread. volgrasp's trial also closes
untouching joints on until contact after the close; in this scene every finger already
touches the cylinder then, so that phase adds no step.

    python3 -m venv bench/.venv-mujoco && bench/.venv-mujoco/bin/pip install mujoco==3.3.7 numpy==2.2.6
    bench/.venv-mujoco/bin/python bench/grasp_mujoco.py
    cargo bench -p volgrasp-grasp      # the same scene in volgrasp
"""

import math
import time

import mujoco
import numpy as np

DT = 1.0 / 240.0
SIDE, HEIGHT = 0.066, 0.017
PROXIMAL, DISTAL, RADIUS = 0.0865, 0.0685, 0.011
KNUCKLE = math.pi / 3
FLEX = 0.3
# volgrasp's pre-shape (TrialParams::preshape_rad): proximal at -0.6, distal at 0.3 rad.
PRESHAPE = (-0.6, 0.3)


def cylinder_mesh(r=0.025, z0=0.0, z1=0.2, segments=32):
    ring = [(r * math.cos(2 * math.pi * k / segments), r * math.sin(2 * math.pi * k / segments)) for k in range(segments)]
    return " ".join(f"{x:.6f} {y:.6f} {z}" for z in (z0, z1) for x, y in ring)


def finger(name, base, closes, knuckle_axis):
    flex = np.cross([0, 0, 1], closes)
    axis = " ".join(f"{a:g}" for a in flex)
    phalanges = f"""
          <body name="{name}_proximal">
            <joint name="{name}_1" type="hinge" axis="{axis}" range="-90 90"/>
            <geom type="capsule" fromto="0 0 0 0 0 {PROXIMAL}" size="{RADIUS}" mass="0.05" contype="1" conaffinity="0" friction="1"/>
            <body name="{name}_distal" pos="0 0 {PROXIMAL}">
              <joint name="{name}_2" type="hinge" axis="{axis}" range="-90 90"/>
              <geom type="capsule" fromto="0 0 0 0 0 {DISTAL}" size="{RADIUS}" mass="0.05" contype="1" conaffinity="0" friction="1"/>
            </body>
          </body>"""
    if knuckle_axis is None:
        return f'<body name="{name}" pos="{base[0]} {base[1]} {base[2]}" gravcomp="1">{phalanges}</body>'
    return f"""
        <body name="{name}" pos="{base[0]} {base[1]} {base[2]}" gravcomp="1">
          <joint name="{name}_knuckle" type="hinge" axis="0 0 {knuckle_axis}" range="0 90"/>
          <geom type="sphere" size="0.005" mass="0.01" contype="0" conaffinity="0"/>
          {phalanges}
        </body>"""


def model_xml():
    r = SIDE / math.sqrt(3)
    fingers = (
        finger("f1", (r / 2, SIDE / 2, HEIGHT), [-1, 0, 0], 1)
        + finger("f2", (r / 2, -SIDE / 2, HEIGHT), [-1, 0, 0], -1)
        + finger("thumb", (-r, 0, HEIGHT), [1, 0, 0], None)
    )
    joints = ["f1_knuckle", "f1_1", "f1_2", "f2_knuckle", "f2_1", "f2_2", "thumb_1", "thumb_2"]
    actuators = "".join(
        f'<position joint="{j}" kp="2" kv="0.05" forcerange="-3 3"/>' for j in joints
    ) + "".join(f'<position joint="palm_{a}" kp="4000" kv="150"/>' for a in "xyz")
    return f"""
<mujoco>
  <option timestep="{DT}" gravity="0 0 -9.81" integrator="implicitfast"/>
  <asset><mesh name="cylinder" vertex="{cylinder_mesh()}"/></asset>
  <worldbody>
    <geom type="plane" size="1 1 0.1" friction="0.5" contype="1" conaffinity="1"/>
    <body name="object" pos="0 0 0">
      <freejoint/>
      <geom type="mesh" mesh="cylinder" density="500" friction="0.8" contype="1" conaffinity="1"/>
    </body>
    <body name="base" pos="0 0 0.31" quat="0 1 0 0">
      <body name="palm" gravcomp="1">
        <joint name="palm_x" type="slide" axis="1 0 0"/>
        <joint name="palm_y" type="slide" axis="0 1 0"/>
        <joint name="palm_z" type="slide" axis="0 0 1"/>
        <geom type="box" size="0.045 0.045 0.0225" pos="0 0 -0.0225" mass="0.6" contype="1" conaffinity="0" friction="1"/>
        {fingers}
      </body>
    </body>
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


def joints(flex, distal=None):
    distal = flex if distal is None else distal
    return [KNUCKLE, flex, distal, KNUCKLE, flex, distal, flex, distal]


def trial(model, data, rng):
    mujoco.mj_resetData(model, data)
    yaw = rng.uniform(-1, 1) * math.radians(10)
    data.qpos[0:2] = rng.uniform(-0.01, 0.01, 2)
    data.qpos[3:7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    palm, obj = model.body("palm").id, model.body("object").id
    steps = 0

    def move(seconds, a, b):
        nonlocal steps
        n = round(seconds / DT)
        for k in range(1, n + 1):
            t = k / n
            data.ctrl[:] = [x + (y - x) * t for x, y in zip(a, b)]
            mujoco.mj_step(model, data)
            steps += 1

    open_, closed = joints(min(FLEX, PRESHAPE[0]), min(FLEX, PRESHAPE[1])), joints(FLEX)
    start, grasp, lifted = [0, 0, 0], [0, 0, 0.1], [0, 0, 0.1 - 0.15]
    move(0.3, open_ + start, open_ + start)
    move(0.5, open_ + start, open_ + grasp)
    move(0.6, open_ + grasp, closed + grasp)
    move(0.15, closed + grasp, closed + grasp)

    def in_palm():
        return data.xmat[palm].reshape(3, 3).T @ (data.xipos[obj] - data.xpos[palm])

    held = in_palm()
    move(1.0, closed + grasp, closed + lifted)
    move(1.0, closed + lifted, closed + lifted)
    return np.linalg.norm(in_palm() - held) < 0.02, steps


def main():
    model = mujoco.MjModel.from_xml_string(model_xml())
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    trials, held, steps = 40, 0, 0
    started = time.process_time()
    for _ in range(trials):
        ok, n = trial(model, data, rng)
        held += ok
        steps += n
    seconds = time.process_time() - started
    print(
        f"MuJoCo {mujoco.__version__}: {trials} lift trials in {seconds:.2f} CPU s: "
        f"{trials / seconds:.1f} trials/s, {steps / seconds:.0f} steps/s, {held} held"
    )


if __name__ == "__main__":
    main()
