#!/usr/bin/env python3
"""
Peer side of the core benchmark: the `imitation` library's MCE IRL passes.

Runs under the private interpreter ``benchmarks/.peer_env/bin/python`` (made by
``benchmarks/setup_imitation_env.sh``), never under the package's Python, and
imports nothing from elirl_ros: ``bench_core.py`` starts it as a subprocess::

    .peer_env/bin/python bench_imitation.py IN.npz OUT.npz

IN.npz holds the finite-horizon problem (keys below); OUT.npz receives

* ``D`` : ndarray of shape (H + 1, S), imitation's ``D[t, s]`` (row H is the
  state after the last action: imitation propagates one step further than a
  demonstration of H state-action pairs reaches),
* ``Dcum`` : ndarray of shape (S,), imitation's ``Dcum`` (undiscounted sum of
  all H + 1 rows),
* ``pi`` : ndarray of shape (H, S, A), imitation's soft policy ``pi[t, s, a]``,
* ``times_partition``, ``times_occupancy`` : ndarray of shape (repeats,),
  wall seconds for ``mce_partition_fh`` and for ``mce_occupancy_measures``
  given pi; ``times``, ``cpu_times``: wall and process-CPU seconds of both,
* ``step_times``, ``step_cpu_times`` : ndarray of shape (repeats,), wall and
  CPU seconds of one ``MCEIRL`` training iteration (``MCEIRL._train_step``,
  the body of ``MCEIRL.train``'s loop: soft planning, occupancy, torch
  backward and an Adam step) with a linear reward net on the features, after
  one untimed warm-up iteration,
* ``step_error`` : str, empty unless the MCEIRL timing failed,
* ``versions`` : JSON string of the peer environment's package versions.

Keys of IN.npz: ``P`` (S, A, S) dense transition tensor ``P[s, a, s']``,
``features`` (S, d), ``reward`` (S,) (= features @ theta), ``horizon`` (),
``initial_state_dist`` (S,), ``demo_state_om`` (S,) (demonstrations' state
occupancy for MCEIRL), ``repeats`` ().
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import importlib.metadata  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from imitation.algorithms import mce_irl  # noqa: E402


def _versions():
    out = {"python": sys.version.split()[0]}
    for name in ("imitation", "torch", "numpy", "scipy", "gymnasium",
                 "stable-baselines3", "seals"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["torch_threads"] = torch.get_num_threads()
    return out


def tabular_env(P, features, reward, horizon, initial_state_dist):
    """
    Duck-typed stand-in for ``seals.base_envs.TabularModelPOMDP``.

    ``mce_partition_fh`` and ``mce_occupancy_measures`` read exactly these
    attributes (imitation 1.0.1): ``horizon``, ``state_dim``, ``action_dim``,
    ``transition_matrix`` (S, A, S), ``reward_matrix`` (S,),
    ``initial_state_dist`` (S,), plus ``observation_matrix`` (S, d) for MCEIRL.
    """
    n_states, n_actions, _ = P.shape
    return types.SimpleNamespace(
        horizon=int(horizon), state_dim=n_states, action_dim=n_actions,
        transition_matrix=P, reward_matrix=reward,
        initial_state_dist=initial_state_dist, observation_matrix=features)


def time_mceirl_steps(env, features, demo_state_om, repeats):
    """Wall and CPU seconds of ``repeats`` MCEIRL iterations (linear reward net)."""
    import gymnasium as gym
    from imitation.rewards import reward_nets

    n_states, d = features.shape
    env.state_space = gym.spaces.Discrete(n_states)
    env.action_space = gym.spaces.Discrete(env.action_dim)
    env.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(d,))
    net = reward_nets.BasicRewardNet(env.observation_space, env.action_space, hid_sizes=[],
                                     use_action=False, use_next_state=False, use_done=False)
    trainer = mce_irl.MCEIRL(demo_state_om, env, net, rng=np.random.default_rng(0),
                             log_interval=None)
    obs = torch.as_tensor(features, dtype=net.dtype)
    trainer._train_step(obs)  # untimed warm-up: torch's one-off lazy initialisation
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        trainer._train_step(obs)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return walls, cpus


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        raise SystemExit("usage: bench_imitation.py IN.npz OUT.npz")
    torch.set_num_threads(1)
    with np.load(argv[0], allow_pickle=False) as data:
        P = np.ascontiguousarray(data["P"], dtype=np.float64)
        features = data["features"]
        reward = data["reward"]
        horizon = int(data["horizon"])
        start = data["initial_state_dist"]
        demo_state_om = data["demo_state_om"]
        repeats = int(data["repeats"])
    env = tabular_env(P, features, reward, horizon, start)

    t_part, t_occ, t_all, c_all = [], [], [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        _, _, pi = mce_irl.mce_partition_fh(env, reward=reward)
        t1 = time.perf_counter()
        D, Dcum = mce_irl.mce_occupancy_measures(env, reward=reward, pi=pi)
        t2, c2 = time.perf_counter(), time.process_time()
        t_part.append(t1 - t0)
        t_occ.append(t2 - t1)
        t_all.append(t2 - t0)
        c_all.append(c2 - c0)
    step_error = ""
    try:
        s_wall, s_cpu = time_mceirl_steps(env, features, demo_state_om, repeats)
    except Exception as exc:  # noqa: BLE001 - reported, the pass timings still count
        s_wall, s_cpu, step_error = [], [], f"{type(exc).__name__}: {exc}"
    np.savez(argv[1], D=D, Dcum=Dcum, pi=pi,
             step_times=np.asarray(s_wall, dtype=float),
             step_cpu_times=np.asarray(s_cpu, dtype=float), step_error=np.asarray(step_error),
             times_partition=np.asarray(t_part), times_occupancy=np.asarray(t_occ),
             times=np.asarray(t_all), cpu_times=np.asarray(c_all),
             versions=np.asarray(json.dumps(_versions())))


if __name__ == "__main__":
    main()
