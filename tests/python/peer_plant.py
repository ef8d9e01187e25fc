"""Our plant against its peers: the same open-loop rotor commands through rotorpy 3.0.0 and
drone-models 0.1.0, configured with our plant's numbers and effects.

Usage: peer_plant.py IN.json  (written by tests/tests/peer.rs)

IN.json holds the vehicle's numbers and, per scenario, the tick, the commanded rotor speeds and
our plant's trajectory under each of its configurations (`hub` = drag at each hub, `centre` = one
drag at the centre of mass, `dm` = no drag, drone-models' speed-dependent lag and rotor
inertia). Each peer is integrated here per 2 ms tick with the command held (scipy's DOP853,
rtol 1e-12), from our plant's initial state:

* rotorpy `Multirotor` (aero on: rotor drag at each hub from the hub's own airspeed, the body's
  rotation included; first-order motor lag; yaw torque k_m Omega^2; no rotor inertia); its own
  `step` with the integrator's tolerances tightened and its wind state for the steady wind;
* drone-models `first_principles.dynamics` (thrust and torque quadratic in the rotor speed, its
  speed-dependent lag, rotor inertia's reaction and gyroscopic torques; no drag here): its
  derivative of position, velocity, body rates and rotor speeds; the attitude is integrated from
  the body rates with the quaternion derivative written here (drone-models 0.1.0's
  `ang_vel2quat_dot` treats its xyzw quaternion as scalar-first). Also run with the x component
  of its gyroscopic torque negated (`dm_fixed`), the sign the angular momentum balance gives.

Prints JSON: per scenario and comparison, the largest error over the run of each state group
relative to that group's largest excursion in the peer's run (floored: 1 mm, 1 mm/s, 1 mrad,
1 mrad/s, 1 rad/s).
"""

import json
import os
import sys
import warnings

# drone-models needs scipy's array API on, set before scipy is first imported
os.environ.setdefault("SCIPY_ARRAY_API", "1")

import numpy as np
import scipy.integrate
from scipy.spatial.transform import Rotation

from rotorpy.vehicles.multirotor import Multirotor
from drone_models.first_principles import dynamics as dm_dynamics

RPM = 60.0 / (2.0 * np.pi)  # RPM per rad/s
TOL = dict(method="DOP853", rtol=1e-12, atol=1e-12)
FLOORS = {"p": 1e-3, "v": 1e-3, "q": 1e-3, "w": 1e-3, "rotor": 1.0}


def rotorpy_params(v):
    l = v["arm"]
    kd = v["drag"]
    return {
        "mass": v["mass"],
        "Ixx": v["inertia"][0], "Iyy": v["inertia"][1], "Izz": v["inertia"][2],
        "Ixy": 0.0, "Iyz": 0.0, "Ixz": 0.0,
        "num_rotors": 4,
        # our layout: rotor 1 at (+x, +y), 2 (+x, -y), 3 (-x, -y), 4 (-x, +y)
        "rotor_pos": {
            "r1": np.array([l, l, 0.0]), "r2": np.array([l, -l, 0.0]),
            "r3": np.array([-l, -l, 0.0]), "r4": np.array([-l, l, 0.0]),
        },
        # tau_z = k (f1 - f2 + f3 - f4)
        "rotor_directions": np.array([1, -1, 1, -1]),
        "rI": np.zeros(3),
        "c_Dx": 0.0, "c_Dy": 0.0, "c_Dz": 0.0,
        "k_eta": v["kappa"],
        "k_m": v["kappa"] * v["yaw_torque_ratio"],
        "k_d": kd[0],
        "k_z": kd[2],
        "k_h": 0.0,
        "k_flap": 0.0,
        "tau_m": v["tau"],
        "rotor_speed_min": 0.0,
        "rotor_speed_max": 1e5,
        "motor_noise_std": 0.0,
        "k_w": 1.0, "k_v": 1.0, "kp_att": 1.0, "kd_att": 1.0,
    }


def state_of(row):
    """Our plant's sample: p, v, q (w, x, y, z), w, rotor speeds."""
    return (np.array(row["p"]), np.array(row["v"]), np.array(row["q"]),
            np.array(row["w"]), np.array(row["rotor"]))


def run_rotorpy(v, sc):
    quad = Multirotor(rotorpy_params(v), control_abstraction="cmd_motor_speeds", aero=True,
                      enable_ground=False, integrator_kwargs=TOL)
    p, vel, q, w, rotor = state_of(sc["ours"]["hub"][0])
    state = {"x": p.copy(), "v": vel.copy(), "q": np.array([q[1], q[2], q[3], q[0]]),
             "w": w.copy(), "wind": np.array(sc["wind"], dtype=float), "rotor_speeds": rotor.copy()}
    out = [sample(state["x"], state["v"], state["q"], state["w"], state["rotor_speeds"])]
    for cmd in sc["cmd"][:-1]:
        state = quad.step(state, {"cmd_motor_speeds": np.array(cmd)}, v["tick"])
        state["wind"] = np.array(sc["wind"], dtype=float)
        out.append(sample(state["x"], state["v"], state["q"], state["w"], state["rotor_speeds"]))
    return out


def sample(p, vel, q_xyzw, w, rotor):
    q = np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]])
    return {"p": list(p), "v": list(vel), "q": list(q), "w": list(w), "rotor": list(rotor)}


def quat_dot_xyzw(q, w):
    """dq/dt = q * (0, w) / 2 for a scalar-last quaternion."""
    x, y, z, s = q
    wx, wy, wz = w
    return 0.5 * np.array([
        s * wx + y * wz - z * wy,
        s * wy + z * wx - x * wz,
        s * wz + x * wy - y * wx,
        -x * wx - y * wy - z * wz,
    ])


def run_drone_models(v, sc, fix_gyro):
    kr = (2.0 * np.pi / 60.0) ** 2
    j = np.diag(v["inertia"])
    params = dict(
        mass=v["mass"], L=v["arm"], prop_inertia=v["rotor_inertia"],
        gravity_vec=np.array([0.0, 0.0, -9.81]), J=j, J_inv=np.linalg.inv(j),
        rpm2thrust=np.array([0.0, 0.0, v["kappa"] * kr]),
        rpm2torque=np.array([0.0, 0.0, v["kappa"] * v["yaw_torque_ratio"] * kr]),
        # rows: tau_x = l (f1 - f2 - f3 + f4), tau_y = l (-f1 - f2 + f3 + f4),
        # tau_z = k (f1 - f2 + f3 - f4)
        mixing_matrix=np.array([[1.0, -1.0, -1.0, 1.0], [-1.0, -1.0, 1.0, 1.0],
                                [1.0, -1.0, 1.0, -1.0]]),
        drag_matrix=np.zeros((3, 3)),
        # dOmega/dt = k1 (c - Omega) + k2 (c^2 - Omega^2) up, k3, k4 down; in RPM
        rotor_dyn_coef=np.array([1.0 / v["dm_tau_up"], 0.0, 0.0, v["dm_b_down"] / RPM]),
    )
    jr = v["rotor_inertia"]

    def rhs(_t, s, cmd_rpm):
        p, vel, q, w, rot = s[0:3], s[3:6], s[6:10], s[10:13], s[13:17]
        q = q / np.linalg.norm(q)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dp, _dq, dv, dw, drot = dm_dynamics(p, q, vel, w, cmd_rpm, rot, **params)
        dw = np.array(dw, dtype=float)
        if fix_gyro:
            # drone-models' x term is -J_r h w_y; the momentum balance gives +J_r h w_y
            h = np.sum(params["mixing_matrix"][2] * rot / RPM)
            dw = dw + np.linalg.solve(j, np.array([2.0 * jr * h * w[1], 0.0, 0.0]))
        return np.concatenate([dp, dv, quat_dot_xyzw(q, w), dw, drot])

    p, vel, q, w, rotor = state_of(sc["ours"]["dm"][0])
    s = np.concatenate([p, vel, [q[1], q[2], q[3], q[0]], w, rotor * RPM])
    out = [sample(s[0:3], s[3:6], s[6:10], s[10:13], s[13:17] / RPM)]
    for cmd in sc["cmd"][:-1]:
        c = np.array(cmd) * RPM
        sol = scipy.integrate.solve_ivp(rhs, (0.0, v["tick"]), s, args=(c,), **TOL)
        s = sol.y[:, -1]
        s[6:10] /= np.linalg.norm(s[6:10])
        out.append(sample(s[0:3], s[3:6], s[6:10], s[10:13], s[13:17] / RPM))
    return out


def errors(ours, peer):
    """Per state group: max |ours - peer| over the run / max excursion of the peer's run."""
    res = {}
    for g, floor in FLOORS.items():
        a = np.array([r[g] for r in ours])
        b = np.array([r[g] for r in peer])
        n = min(len(a), len(b))
        a, b = a[:n], b[:n]
        scale = max(np.max(np.abs(b - b[0])), floor)
        res[g] = float(np.max(np.abs(a - b)) / scale)
    return res


def main():
    data = json.load(open(sys.argv[1]))
    v = data["vehicle"]
    out = {}
    for name, sc in data["scenarios"].items():
        rp = run_rotorpy(v, sc)
        dm = run_drone_models(v, sc, False)
        dmf = run_drone_models(v, sc, True)
        out[name] = {
            "rotorpy_vs_hub": errors(sc["ours"]["hub"], rp),
            "rotorpy_vs_centre": errors(sc["ours"]["centre"], rp),
            "dm_fixed_vs_dm": errors(sc["ours"]["dm"], dmf),
            "drone_models_vs_dm": errors(sc["ours"]["dm"], dm),
            "final": {
                "rotorpy": rp[-1], "drone_models": dm[-1], "drone_models_fixed": dmf[-1],
            },
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
