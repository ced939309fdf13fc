"""
``make demo``: ELIRL live over DDS on the sample Objectworld bag.

    python -m elirl_ros.demo [--bag BAG.mcap] [--params-file config/learner.yaml]
                             [--out results/demo] [--maps 3] [--map-scale task|panel]
                             [--domain-id N]

1. starts the learner (the installed ``learner`` executable, a subprocess) with
   the parameter file;
2. replays the bag into it over DDS with the ``replay`` executable (waiting for
   each reward, so the result is bit-identical to offline learning);
3. queries every task's reward through ``get_task_reward``;
4. fits single-task MaxEnt IRL on the same demonstrations in-process (the core,
   same base-learner settings) and prints, per task, the number of
   demonstrations, the expected value difference (spec 6.5, soft policies, EVD
   of ``elirl_ros.eval``) of ELIRL and of MaxEnt against the bag's true reward,
   and the times;
5. writes ``reward_maps.png`` (true vs learned reward maps of ``--maps`` tasks
   spread over the stream) and ``evd_vs_tasks.png`` (mean EVD of the tasks seen
   so far, with standard-error bars) to ``--out`` (:mod:`elirl_ros.plots`;
   docs/pictures.md says what to look for);
6. does the same for continuous tasks on ``bags/navigation_sample.mcap`` (a fresh
   learner, ``config/learner_continuous.yaml``: one learner holds one feature
   space): live replay, every reward
   through ``get_task_reward`` (which names the base learner, AME-IRL), live ==
   offline bit for bit, ``reoptimize``, single-task AME-IRL in-process, a continuous-EVD table
   (true return of plans under the true reward minus under the learned one,
   from held-out starts) and ``reward_fields.png`` (true, single-task and ELIRL
   reward fields with the demonstrated and the re-planned paths).
   ``--continuous-bag none`` skips it.

Needs the dev environment (``source tools/env.sh``; ``make demo`` does it).
"""

import argparse
import os
import subprocess
import sys
import time
import warnings
from typing import Any, Dict, List, Set, Tuple

# One BLAS thread, here (threadpoolctl) and in the learner (the environment it
# inherits), unless the caller chose otherwise (elirl_ros.blas). The machine's
# cores are shared, and bit-identical live == offline rewards need the same BLAS
# threading in both processes (multi-threaded reductions round differently).
from elirl_ros.blas import hold_blas_threads

hold_blas_threads()

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def _say(text):
    print(text, flush=True)


def _z(x, digits):
    """``x`` rounded to ``digits`` decimals, never -0.0 (so a table never prints ``-0.000``)."""
    return round(float(x), digits) + 0.0


def _find(kind, name):
    """Find an installed file of elirl_ros (``lib``/``share``) or the source tree's copy."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_prefix, get_package_share_directory
        if kind == 'lib':
            candidates.append(os.path.join(get_package_prefix('elirl_ros'), 'lib', 'elirl_ros',
                                           name))
        else:
            candidates.append(os.path.join(get_package_share_directory('elirl_ros'), name))
    except Exception:   # not installed / no ament index: fall back to the tree
        pass
    if kind == 'lib':
        candidates.append(os.path.join(REPO, 'install', 'elirl_ros', 'lib', 'elirl_ros', name))
    else:
        candidates.insert(0, os.path.join(REPO, name))
    for c in candidates:
        if os.path.exists(c):
            return c
    raise FileNotFoundError(f'{name!r} not found (looked in {candidates}); run make setup')


def read_tasks(bag):
    """
    Task MDPs and demonstrations of a bag, in recorded order.

    Returns
    -------
    mdps : dict of str to TabularMDP
    demos : dict of str to list of (ndarray of shape (T,), ndarray of shape (T,))

    """
    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.convert import demo_from_msg, task_spec_from_msg
    from elirl_ros.core.mdp import TabularMDP
    mdps: Dict[str, Any] = {}
    demos: Dict[str, list] = {}
    with BagReader(bag) as r:
        topics = [t for t, i in r.topics.items()
                  if i.type_name.endswith(('/TaskDescription', '/Demonstration'))]
        for m, msg in r.read_messages(topics):
            if m.type_name.endswith('/TaskDescription'):
                s = task_spec_from_msg(msg)
                mdps[s.task_id] = TabularMDP.from_triples(
                    s.num_states, s.num_actions, s.transition_rows, s.transition_cols,
                    s.transition_probs, s.features.reshape(s.num_states, s.feature_dim),
                    discount=s.discount or None, horizon=s.horizon or None)
                demos.setdefault(s.task_id, [])
            else:
                d = demo_from_msg(msg)
                demos.setdefault(d.task_id, []).append((d.states, d.actions))
    return mdps, demos


class _Client:
    """In-process rclpy client of the learner's services."""

    def __init__(self):
        import rclpy
        from elirl_msgs.srv import GetTaskReward, ListTasks
        from rclpy.executors import SingleThreadedExecutor
        self._ctx = rclpy.Context()
        rclpy.init(context=self._ctx)
        self.node = rclpy.create_node('elirl_demo_client', context=self._ctx)
        self.executor = SingleThreadedExecutor(context=self._ctx)
        self.executor.add_node(self.node)
        self.GetTaskReward, self.ListTasks = GetTaskReward, ListTasks
        from elirl_msgs.msg import TaskReward
        from std_srvs.srv import Trigger
        from elirl_ros.node import qos
        self.Trigger = Trigger
        self.reward_cli = self.node.create_client(GetTaskReward, qos.SERVICE_GET_TASK_REWARD)
        self.list_cli = self.node.create_client(ListTasks, qos.SERVICE_LIST_TASKS)
        self.reopt_cli = self.node.create_client(Trigger, qos.SERVICE_REOPTIMIZE)
        #: (arrival time, task_id, version) of the first reward of every new version:
        #: the learner publishes the refit task first.
        self.updates = []
        self.node.create_subscription(TaskReward, qos.TOPIC_TASK_REWARDS, self._on_reward,
                                      qos.task_rewards_qos())
        from elirl_msgs.msg import TaskDescription
        #: when the first task description was seen (the replay has started publishing)
        self.first_task_time = None
        self.node.create_subscription(TaskDescription, qos.TOPIC_TASKS, self._on_task,
                                      qos.tasks_qos())

    def _on_task(self, msg):
        if self.first_task_time is None:
            self.first_task_time = time.monotonic()

    def _on_reward(self, msg):
        if not self.updates or msg.version > self.updates[-1][2]:
            self.updates.append((time.monotonic(), msg.task_id, msg.version))

    def spin(self, seconds):
        self.executor.spin_once(timeout_sec=seconds)

    def fit_seconds(self, t_start):
        """Per task: summed time from the previous update (or ``t_start``) to its own."""
        out: Dict[str, float] = {}
        prev = t_start
        for t, task_id, _ in self.updates:
            out[task_id] = out.get(task_id, 0.0) + (t - prev)
            prev = t
        return out

    def _call(self, cli, req, timeout=30.0):
        deadline = time.monotonic() + timeout
        while not cli.service_is_ready():
            if time.monotonic() > deadline:
                raise RuntimeError(f'service {cli.srv_name} not available after {timeout} s')
            self.executor.spin_once(timeout_sec=0.05)
        future = cli.call_async(req)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            raise RuntimeError(f'no answer from {cli.srv_name} within {timeout} s')
        return future.result()

    def reoptimize(self):
        return self._call(self.reopt_cli, self.Trigger.Request(), 300.0)

    def wait_ready(self, timeout=30.0):
        return self._call(self.list_cli, self.ListTasks.Request(), timeout)

    def reward(self, task_id):
        return self._call(self.reward_cli, self.GetTaskReward.Request(task_id=task_id))

    def close(self):
        import rclpy
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.shutdown(context=self._ctx)


def _plot(path, tasks, mdps, true, learned, maxent, evd, demos=None, *, positions=None,
          n_tasks=None, option='', scale='task'):
    """
    Draw the reward maps of ``tasks`` (true, ELIRL, MaxEnt) into the PNG ``path``.

    :func:`elirl_ros.plots.reward_maps_figure`: one row per task, grid axes in
    cells, the demonstrations drawn and named in a legend, one colour scale per
    task (``scale='task'``) or per panel (``'panel'``), the tasks shown (stream
    ``positions`` of ``n_tasks``, chosen by ``option``) named in the title.
    """
    from elirl_ros.plots import reward_maps_figure, save
    features = {t: mdps[t].features for t in tasks}
    thetas = {'true': true, 'ELIRL': learned, 'MaxEnt': maxent}
    save(reward_maps_figure(tasks, features, thetas, demos, evd, positions=positions,
                            n_tasks=n_tasks, option=option, scale=scale), path)


def _plot_evd_curve(path, curve, maxent_mean=None):
    """
    Plot mean EVD over the tasks seen so far against the number of tasks seen.

    ``curve``: :func:`evd_per_task`'s ``(n, ELIRL EVDs, MaxEnt EVDs)`` (drawn with
    standard-error bars over the n tasks), or :func:`evd_curve`'s ``(n, mean,
    mean)`` (no error bars). ``maxent_mean`` is not used (kept for callers).
    """
    from elirl_ros.plots import curve_points, evd_curve_figure, save
    points = curve_points([(n, np.atleast_1d(e), np.atleast_1d(m)) for n, e, m in curve])
    save(evd_curve_figure(points, ['ELIRL (current rewards of the tasks seen)',
                                   'single-task MaxEnt IRL (same tasks)'],
                          error="standard error over the tasks seen (one ordering: the bag's; "
                                "none at 1 task)"),
         path)


def evd_curve(bag, config, mdps, true, maxent_evd):
    """
    Return mean soft EVD against the number of tasks seen, replaying ``bag`` offline.

    :func:`evd_per_task` averaged: a list of ``(n, mean EVD of ELIRL over the n
    tasks seen, mean EVD of single-task MaxEnt over them)``.
    """
    return [(n, float(np.mean(e)), float(np.mean(m)))
            for n, e, m in evd_per_task(bag, config, mdps, true, maxent_evd)]


def evd_per_task(bag, config, mdps, true, maxent_evd):
    """
    Return the soft EVD of every task seen against the number seen, replaying ``bag``.

    The bag's messages go into a fresh :class:`elirl_ros.engine.LearnerEngine` in
    recorded order, one ``step()`` each (what the live learner computes); just
    before a task gets its first fit (and at the end) the current rewards of the
    n tasks fitted so far are evaluated (spec 6.5). Returns a list of ``(n, EVDs
    of ELIRL on those n tasks, EVDs of single-task MaxEnt on them)`` (lists of
    float, in the engine's task order).
    """
    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.convert import demo_from_msg, task_spec_from_msg
    from elirl_ros.engine import LearnerEngine
    from elirl_ros.eval.metrics import expected_value_difference
    from elirl_ros.interfaces import DEMO_TYPE, TASK_TYPE

    with BagReader(bag) as r:
        topics = [t for t, i in r.topics.items() if i.type_name in (TASK_TYPE, DEMO_TYPE)]
        messages = [(m.type_name, msg) for m, msg in r.read_messages(topics)]
    engine = LearnerEngine(config)
    curve: List[Tuple[int, List[float], List[float]]] = []
    fitted: Set[str] = set()

    def record():
        ids = [t.task_id for t in engine.rewards()]
        curve.append((len(ids), [
            expected_value_difference(mdps[t.task_id], true[t.task_id], t.theta)
            for t in engine.rewards()], [maxent_evd[t] for t in ids]))

    for kind, msg in messages:
        if kind == DEMO_TYPE and msg.task_id not in fitted and fitted:
            record()                      # n tasks seen; the next demo starts task n + 1
        if kind == TASK_TYPE:
            engine.submit_task(task_spec_from_msg(msg))
        else:
            engine.submit_demo(demo_from_msg(msg))
            fitted.add(msg.task_id)
        engine.step()
    if fitted:
        record()
    return curve


def _parse(argv):
    p = argparse.ArgumentParser(prog='python -m elirl_ros.demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--bag', default=None, help='default: bags/objectworld_sample.mcap')
    p.add_argument('--params-file', default=None, help='default: config/learner.yaml')
    p.add_argument('--out', default=os.path.join('results', 'demo'),
                   help='directory for the PNG (default results/demo)')
    p.add_argument('--maps', type=int, default=3,
                   help='tasks to draw, spread over the stream, first and last included '
                        '(default 3; the number of tasks or more: every task; 0: none)')
    p.add_argument('--map-scale', choices=('task', 'panel'), default=None,
                   help='colour scale of the reward pictures: one per task (row) or one per '
                        'panel (default: task for reward_maps.png, panel for '
                        'reward_fields.png)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID for the demo (default: yours when ROS_DOMAIN_ID is '
                        'set, else one from the pid, 101..200)')
    p.add_argument('--continuous-bag', default=None,
                   help="default: bags/navigation_sample.mcap; 'none' skips the continuous part")
    p.add_argument('--continuous-params-file', default=None,
                   help='default: config/learner_continuous.yaml')
    return p.parse_args(argv)


def demo_domain_id(chosen, yours):
    """
    Return the demo's ``ROS_DOMAIN_ID`` (str) and why it is that one.

    ``--domain-id`` first; else the caller's ``ROS_DOMAIN_ID`` when set, so ``ros2
    topic echo`` in the same shell sees the demo's learner; else one from the pid
    (101..200), which keeps the demo apart from nodes on the default domain 0.
    """
    if chosen is not None:
        return str(int(chosen)), '--domain-id'
    if yours is not None and yours.strip():
        return yours.strip(), 'yours, from ROS_DOMAIN_ID; --domain-id N for another'
    return (str(101 + os.getpid() % 100),
            'ROS_DOMAIN_ID is not set: one from the pid, apart from the default domain 0; '
            'set it, or --domain-id N, to choose')


def main(argv=None):
    """Run the demo; return the exit status."""
    args = _parse(sys.argv[1:] if argv is None else argv)
    bag = args.bag or _find('share', os.path.join('bags', 'objectworld_sample.mcap'))
    params_file = args.params_file or _find('share', os.path.join('config', 'learner.yaml'))
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'], why = demo_domain_id(args.domain_id, os.environ.get('ROS_DOMAIN_ID'))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    warnings.simplefilter('ignore')

    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.engine import EngineConfig
    from elirl_ros.engine.params import read_params_file
    from elirl_ros.eval.metrics import expected_value_difference
    from elirl_ros.offline.generate import read_true_rewards

    _say(f'[demo] bag {bag}; parameters {params_file}; ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]} '
         f'({why})')
    mdps, demos = read_tasks(bag)
    true = read_true_rewards(bag)
    params = read_params_file(params_file)
    S, A, d = mdps[next(iter(mdps))].n_states, mdps[next(iter(mdps))].n_actions, \
        mdps[next(iter(mdps))].n_features
    _say(f'[demo] {len(mdps)} tasks, {sum(map(len, demos.values()))} demonstrations; '
         f'S={S} A={A} d={d}; k={params.get("k")} mu={params.get("mu")} '
         f'lam={params.get("lam")} hessian={params.get("hessian")}')

    learner = subprocess.Popen(
        [_find('lib', 'learner'), '--ros-args', '--params-file', params_file],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = None
    try:
        client = _Client()
        client.wait_ready()
        _say('[demo] learner up; replaying the bag (waiting for each reward) ...')
        t0 = time.monotonic()
        rep = subprocess.Popen([_find('lib', 'replay'), bag], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
        n_seen = 0
        while rep.poll() is None:
            client.spin(0.05)
            if len(client.updates) >= n_seen + 8:
                n_seen = len(client.updates)
                _say(f'[demo]   {n_seen} updates of L so far ({time.monotonic() - t0:.1f} s)')
        out = rep.stdout.read() if rep.stdout is not None else ''
        replay_s = time.monotonic() - t0
        if rep.returncode != 0:
            _say(out)
            raise RuntimeError(f'replay failed with exit status {rep.returncode}')
        client.spin(0.2)
        lines = [ln for ln in out.splitlines() if ln.startswith('replayed')]
        _say('[demo] ' + (lines[0] if lines else f'replay done in {replay_s:.1f} s'))
        # The first task description can reach this client after the learner's first
        # reward (they come from different publishers, discovered separately); then
        # the replay's start is the only safe origin.
        start = client.first_task_time
        if start is None or (client.updates and start > client.updates[0][0]):
            start = t0
        elirl_s = client.fit_seconds(start)

        def query():
            thetas, ms, nd = {}, {}, {}
            for t in mdps:
                q0 = time.perf_counter()
                resp = client.reward(t)
                ms[t] = (time.perf_counter() - q0) * 1e3
                if not resp.found:
                    raise RuntimeError(f'learner has no reward for {t}: {resp.message}')
                thetas[t] = np.array(resp.reward.theta)
                nd[t] = resp.reward.num_demonstrations
            return thetas, ms, nd
        learned, query_ms, ndemos = query()
        r = client.reoptimize()
        _say(f'[demo] reoptimize: {r.message}')
        reopt, _, _ = query()
        _say(f'[demo] queried {len(learned)} rewards through get_task_reward')
    finally:
        if client is not None:
            client.close()
        learner.terminate()
        try:
            learner.wait(30)
        except subprocess.TimeoutExpired:
            learner.kill()
    _say('[demo] offline learning from the same bag (python -m elirl_ros.bag learn) ...')
    from elirl_ros.engine.params import config_from_params_file
    from elirl_ros.offline.learn import learn_from_bag
    offline, _ = learn_from_bag(bag, config_from_params_file(params_file))
    same = all(np.array_equal(r.theta, learned[r.task_id]) for r in offline.rewards())
    _say(f'[demo] live rewards {"==" if same else "!="} offline rewards '
         f'({"bit-identical" if same else "DIFFERENT"}, {len(learned)} tasks)')
    _say('[demo] single-task MaxEnt IRL on the same demonstrations (in-process) ...')
    default = EngineConfig()   # the learner's defaults for what the params file omits
    base = MaxEntIRL(hessian=params.get('hessian', default.hessian),
                     l2=params.get('l2', default.l2), tol=params.get('tol', default.tol),
                     max_iter=params.get('max_iter', default.max_iter))
    maxent, maxent_s, evd = {}, {}, {}
    for t in mdps:
        m0 = time.perf_counter()
        maxent[t] = np.asarray(base.fit(mdps[t], demos[t]).alpha)
        maxent_s[t] = time.perf_counter() - m0
        evd[t] = {'ELIRL': expected_value_difference(mdps[t], true[t], learned[t]),
                  'reopt': expected_value_difference(mdps[t], true[t], reopt[t]),
                  'MaxEnt': expected_value_difference(mdps[t], true[t], maxent[t])}
    head = (f'{"task":20} {"demos":>5} {"EVD ELIRL":>10} {"EVD reopt":>10} {"EVD MaxEnt":>10} '
            f'{"ELIRL s":>8} {"MaxEnt s":>8} {"query ms":>8}')
    _say('')
    _say(head)
    _say('-' * len(head))
    for t in mdps:
        e = {k: _z(v, 4) for k, v in evd[t].items()}
        _say(f'{t:20} {ndemos[t]:>5} {e["ELIRL"]:>10.4f} {e["reopt"]:>10.4f} '
             f'{e["MaxEnt"]:>10.4f} {elirl_s.get(t, 0.0):>8.2f} {maxent_s[t]:>8.2f} '
             f'{query_ms[t]:>8.1f}')
    mean = {k: float(np.mean([evd[t][k] for t in mdps])) for k in ('ELIRL', 'reopt', 'MaxEnt')}
    _say('-' * len(head))
    m = {k: _z(v, 4) for k, v in mean.items()}
    _say(f'{"mean | total s":20} {"":>5} {m["ELIRL"]:>10.4f} {m["reopt"]:>10.4f} '
         f'{m["MaxEnt"]:>10.4f} {sum(elirl_s.values()):>8.2f} '
         f'{sum(maxent_s.values()):>8.2f} {np.mean(list(query_ms.values())):>8.1f}')
    _say(f'EVD: soft-optimal policies on the training layout, lower is better (spec 6.5). '
         f'ELIRL s: live, from the previous update (or the first task description) to '
         f'the task\'s reward arriving over DDS (fit + L update + transport + replay), '
         f'summed over its {max(ndemos.values())} updates; '
         f'whole replay {replay_s:.1f} s. MaxEnt s: single-task fit on all demonstrations, '
         'in-process. reopt: after the reoptimize service (every task re-encoded on the '
         'final L).')
    os.makedirs(args.out, exist_ok=True)
    from elirl_ros.plots import select_tasks
    png = os.path.join(args.out, 'reward_maps.png')
    ids = list(mdps)
    shown = select_tasks(len(ids), args.maps)
    if shown:
        _plot(png, [ids[i] for i in shown], mdps, true, learned, maxent, evd, demos,
              positions=shown, n_tasks=len(ids), option=f'--maps {args.maps}',
              scale=args.map_scale or 'task')
        _say(f'[demo] wrote {png}')
    else:
        _say(f'[demo] --maps {args.maps}: no reward maps drawn')
    per_task = evd_per_task(bag, config_from_params_file(params_file), mdps, true,
                            {t: evd[t]['MaxEnt'] for t in mdps})
    curve = [(n, float(np.mean(e)), float(np.mean(m))) for n, e, m in per_task]
    png = os.path.join(args.out, 'evd_vs_tasks.png')
    _plot_evd_curve(png, per_task)
    _say('[demo] EVD against tasks seen: ' + ', '.join(
        f'{n}: {_z(e, 3):.3f}' for n, e, _ in curve[::max(1, len(curve) // 4)] + curve[-1:]))
    _say(f'[demo] wrote {png}')
    if args.continuous_bag != 'none':
        cbag = args.continuous_bag or _find('share', os.path.join('bags',
                                                                  'navigation_sample.mcap'))
        cparams = args.continuous_params_file or _find(
            'share', os.path.join('config', 'learner_continuous.yaml'))
        continuous_demo(cbag, cparams, env, args.out, args.maps,
                        scale=args.map_scale or 'panel')
    return 0


def read_continuous_tasks(bag):
    """
    Continuous task models and demonstrations of a bag, in recorded order.

    Returns
    -------
    tasks : dict of str to ContinuousTask
    demos : dict of str to list of (ndarray of shape (T, n), ndarray of shape (T, m))

    """
    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.convert import demo_from_msg, task_spec_from_msg
    from elirl_ros.core.continuous import ContinuousTask, make_task
    tasks: Dict[str, ContinuousTask] = {}
    demos: Dict[str, List[Tuple[np.ndarray, np.ndarray]]] = {}
    with BagReader(bag) as r:
        topics = [t for t, i in r.topics.items()
                  if i.type_name.endswith(('/TaskDescription', '/Demonstration'))]
        for m, msg in r.read_messages(topics):
            if m.type_name.endswith('/TaskDescription'):
                s = task_spec_from_msg(msg)
                tasks[s.task_id] = make_task(s.dynamics, s.dynamics_params, s.feature_family,
                                             s.feature_params, s.state_dim, s.action_dim)
                demos.setdefault(s.task_id, [])
            else:
                d = demo_from_msg(msg)
                demos.setdefault(d.task_id, []).append(
                    (d.state_sequence.reshape(-1, d.state_dim),
                     d.action_sequence.reshape(-1, d.action_dim)))
    return tasks, demos


def continuous_demo(bag, params_file, env, out_dir, n_maps=3, n_starts=3, scale='panel'):
    """
    Run step 6 of the module docstring: continuous tasks live, checked, evaluated, drawn.

    ``reward_fields.png`` shows ``n_maps`` tasks spread over the stream
    (:func:`elirl_ros.plots.select_tasks`; none for 0) with one colour scale per
    panel or per task (``scale``).
    """
    from elirl_ros.core.ameirl import AMEIRL
    from elirl_ros.domains.navigation import NavigationConfig, NavigationTask, random_starts
    from elirl_ros.engine.kinds import CONTINUOUS_HESSIAN
    from elirl_ros.engine.params import config_from_params_file
    from elirl_ros.experiments.navigation import _Evaluator, _field_features
    from elirl_ros.plots import plot_reward_fields, select_tasks
    from elirl_ros.offline.generate import read_true_rewards
    from elirl_ros.offline.learn import learn_from_bag

    tasks, demos = read_continuous_tasks(bag)
    true = read_true_rewards(bag)
    first = next(iter(tasks))
    T = demos[first][0][1].shape[0]
    _say(f'[demo] continuous: bag {bag}: {len(tasks)} tasks, '
         f'{sum(map(len, demos.values()))} demonstrations of T={T}; '
         f'{tasks[first].dynamics.name}, d={tasks[first].n_features}')
    learner = subprocess.Popen(
        [_find('lib', 'learner'), '--ros-args', '--params-file', params_file],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = None
    try:
        client = _Client()
        client.wait_ready()
        t0 = time.monotonic()
        rep = subprocess.run([_find('lib', 'replay'), bag], env=env, capture_output=True,
                             text=True, timeout=600)
        if rep.returncode != 0:
            _say(rep.stdout + rep.stderr)
            raise RuntimeError(f'replay failed with exit status {rep.returncode}')
        lines = [ln for ln in rep.stdout.splitlines() if ln.startswith('replayed')]
        _say('[demo] ' + (lines[0] if lines else f'replayed in {time.monotonic() - t0:.1f} s'))

        def query():
            thetas, fitted_by = {}, set()
            for t in tasks:
                resp = client.reward(t)
                if not resp.found:
                    raise RuntimeError(f'learner has no reward for {t}: {resp.message}')
                thetas[t] = np.array(resp.reward.theta)
                fitted_by.add(resp.message)
                if len(resp.state_rewards):
                    raise RuntimeError(f'{t}: a continuous task got state_rewards')
            return thetas, fitted_by
        learned, fitted_by = query()
        _say(f'[demo] queried {len(learned)} rewards through get_task_reward: '
             f'{", ".join(sorted(fitted_by))}; state_rewards empty')
        _say(f'[demo] reoptimize: {client.reoptimize().message}')
        reopt, _ = query()
    finally:
        if client is not None:
            client.close()
        learner.terminate()
        try:
            learner.wait(30)
        except subprocess.TimeoutExpired:
            learner.kill()
    config = config_from_params_file(params_file)
    offline, _ = learn_from_bag(bag, config)
    same = all(np.array_equal(r.theta, learned[r.task_id]) for r in offline.rewards())
    _say(f'[demo] continuous live rewards {"==" if same else "!="} offline rewards '
         f'({"bit-identical" if same else "DIFFERENT"}, {len(learned)} tasks)')
    nav = NavigationConfig(horizon=T, n_eval_starts=n_starts)
    starts = random_starts(nav, np.random.default_rng(0), n_starts)
    base = AMEIRL(CONTINUOUS_HESSIAN, l2=config.l2, max_iter=config.max_iter, seed=config.seed)
    records, single, single_s = [], {}, {}
    for t, task in tasks.items():
        m0 = time.perf_counter()
        single[t] = base.fit(task, demos[t]).alpha
        single_s[t] = time.perf_counter() - m0
        records.append(NavigationTask(t, task, true[t], np.zeros(1), tuple(demos[t]), starts,
                                      nav))
    ev = _Evaluator(records, nav, seed=1)
    head = (f'{"task":12} {"demos":>5} {"EVD ELIRL":>10} {"EVD reopt":>10} '
            f'{"EVD AME-IRL":>12} {"AME-IRL s":>9}')
    _say('')
    _say(head)
    _say('-' * len(head))
    rows = []
    for i, t in enumerate(tasks):
        rows.append((ev.evd(i, learned[t]), ev.evd(i, reopt[t]), ev.evd(i, single[t])))
        r = [_z(x, 3) for x in rows[-1]]
        _say(f'{t:12} {len(demos[t]):>5} {r[0]:>10.3f} {r[1]:>10.3f} '
             f'{r[2]:>12.3f} {single_s[t]:>9.2f}')
    _say('-' * len(head))
    means = np.mean(rows, axis=0)
    mz = [_z(x, 3) for x in means]
    _say(f'{"mean | total":12} {"":>5} {mz[0]:>10.3f} {mz[1]:>10.3f} {mz[2]:>12.3f} '
         f'{sum(single_s.values()):>9.2f}')
    _say(f'continuous EVD: true return of {T}-step plans under the true reward minus under '
         f'the learned one, mean over {n_starts} held-out starts (lower is better); mean '
         f'true return of the true plans '
         f'{np.mean([o.true_return.mean() for o in ev.optimal]):.2f}.')
    shown = select_tasks(len(records), n_maps)
    if not shown:
        _say(f'[demo] --maps {n_maps}: no reward fields drawn')
        return same
    lin, feats = _field_features(nav, records[0].task)
    drawn = [records[i] for i in shown]
    fields = {'lin': lin, 'grid_features': feats, 'tasks': drawn, 'evaluator': ev,
              'indices': shown, 'n_tasks': len(records), 'option': f'--maps {n_maps}',
              'theta': {'true': [r.theta_true for r in drawn],
                        'single-task AME-IRL': [single[r.task_id] for r in drawn],
                        'ELIRL (live)': [learned[r.task_id] for r in drawn],
                        'ELIRL re-optimised': [reopt[r.task_id] for r in drawn]}}
    os.makedirs(out_dir, exist_ok=True)
    png = plot_reward_fields(fields, os.path.join(out_dir, 'reward_fields.png'), scale=scale)
    _say(f'[demo] wrote {png}')
    return same


if __name__ == '__main__':
    sys.exit(main())
