"""`simulator-server bench`: env steps per second in-process and over TCP, and render time alone.

In-process: a seeded random policy steps the environment (physics + render + task logic + the frame),
measured twice: with the time spent in resets taken out, and with resets counted (what an RL user who
resets at every episode end sees: the headline). Reset time is the median over 100 seeds after 20 warm-up
resets (textures are cached per process, so a long run's resets look like these). Over TCP: the same
random policy through `simulator-server serve`, with 1 and 4 client processes, and with `--workers 2`
(reset time taken out). Figures are medians of 0.25 s windows.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from simulator_server.config import ACTIONS, WorldConfig, replace_nested
from simulator_server.env import NavigationEnv

POLICY = np.array([0.55, 0.05, 0.2, 0.2])  # mostly forward, so the agent travels and meets walls


def _windows(step: Any, seconds: float, window: float = 0.25, count_resets: bool = False) -> tuple[float, int]:
    """Median steps/s over windows of `window` seconds, and the total steps.

    `step()` returns `(steps, seconds spent on resets)`; reset time is taken out of each window unless
    `count_resets`.
    """
    rates, total = [], 0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0, n, excluded = time.perf_counter(), 0, 0.0
        while time.perf_counter() - t0 < window:
            k, r = step()
            n += k
            excluded += r
        rates.append(n / (time.perf_counter() - t0 - (0.0 if count_resets else excluded)))
        total += n
    return statistics.median(rates), total


def in_process(task: str, seconds: float, config: WorldConfig) -> dict[str, float]:
    """Steps/s and render µs for one task in this process."""
    env = NavigationEnv(task, config=config)
    rng = np.random.default_rng(0)
    seed = [0]
    env.reset(seed=0)

    def step() -> tuple[int, float]:
        actions = rng.choice(4, 64, p=POLICY)
        done, reset_time = 0, 0.0
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            done += 1
            if terminated or truncated:
                seed[0] += 1
                t0 = time.perf_counter()
                env.reset(seed=seed[0])
                reset_time += time.perf_counter() - t0
                break
        return done, reset_time

    for s in range(20):
        env.reset(seed=1000 + s)
    resets = []
    for s in range(100):
        t0 = time.perf_counter()
        env.reset(seed=2000 + s)
        resets.append(time.perf_counter() - t0)
    env.reset(seed=0)
    rate, _ = _windows(step, seconds)
    rate_with_resets, _ = _windows(step, seconds, count_resets=True)
    env.reset(seed=0)
    world = env.world
    samples = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(200):
            world.render()
        samples.append((time.perf_counter() - t0) / 200)
    return {
        "steps_per_s": rate,
        "steps_per_s_with_resets": rate_with_resets,
        "render_us": statistics.median(samples) * 1e6,
        "reset_ms": statistics.median(resets) * 1e3,
    }


def labelled(task: str, seconds: float, config: WorldConfig, goal: bool) -> float:
    """Steps/s of labelled rounds the teacher plays (`label=True`, its action taken each frame: what
    collection steps), with `goal` its target's `teacher_goal` too; resets taken out."""
    env = NavigationEnv(task, config=config, label=True)
    seed = [0]
    _, info = env.reset(seed=0, options={"goal": goal})

    def step() -> tuple[int, float]:
        nonlocal info
        for done in range(1, 65):
            _, _, terminated, truncated, info = env.step(info["teacher_action"])
            if terminated or truncated:
                seed[0] += 1
                t0 = time.perf_counter()
                _, info = env.reset(seed=seed[0], options={"goal": goal})
                return done, time.perf_counter() - t0
        return 64, 0.0

    return _windows(step, seconds)[0]


def _tcp_client(args: tuple[int, str, float, int]) -> float:
    port, task, seconds, seed = args
    from protocol import Client

    rng = np.random.default_rng(seed)
    with Client("127.0.0.1", port, name="bench") as client:
        client.request("reset", task=task, seed=seed)
        counter = [seed]

        def step() -> tuple[int, float]:
            reset_time = 0.0
            for a in rng.choice(4, 32, p=POLICY):
                reply = client.request("step", action=ACTIONS[a])
                if reply["terminated"] or reply["truncated"]:
                    counter[0] += 1000
                    t0 = time.perf_counter()
                    client.request("reset", task=task, seed=counter[0])
                    reset_time += time.perf_counter() - t0
            return 32, reset_time

        rate, _ = _windows(step, seconds)
    return rate


def vector(task: str, seconds: float, config: WorldConfig, num_envs: int = 16, workers: int | None = None) -> float:
    """Steps/s (environment steps, auto-resets counted) of the native vector env of `num_envs` on `workers`
    processes (default: `auto_workers`)."""
    from simulator_server.vector_env import NavigationVectorEnv

    envs = NavigationVectorEnv(task, num_envs, config=config, workers=workers)
    try:
        return _vector_rate(envs, seconds)
    finally:
        envs.close()


def _vector_rate(envs: Any, seconds: float) -> float:
    """Environment steps/s of a vector env under the random policy, auto-resets counted. The actions are
    drawn 64 steps at a time, as `in_process` draws them."""
    envs.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> tuple[int, float]:
        for actions in rng.choice(4, (64, envs.num_envs), p=POLICY):
            envs.step(actions)
        return 64 * envs.num_envs, 0.0

    rate, _ = _windows(step, seconds, count_resets=True)
    return rate


def vector_scaling(task: str, seconds: float, config: WorldConfig, sizes: tuple[int, ...] = (2, 4, 8, 16, 32)) -> dict:
    """The native vector env against one environment (`in_process`, resets counted), in the same run: for each
    size its steps/s on `auto_workers` processes and on one, and the ratios; medians of 0.25 s windows."""
    from simulator_server.vector_env import auto_workers

    single = in_process(task, seconds, config)["steps_per_s_with_resets"]
    rows = {}
    for n in sizes:
        workers = auto_workers(n)
        pooled = vector(task, seconds, config, n, workers)
        alone = pooled if workers == 1 else vector(task, seconds, config, n, 1)
        rows[n] = {"workers": workers, "steps_per_s": pooled, "one_process_steps_per_s": alone,
                   "vs_single": pooled / single, "vs_one_process": pooled / alone}  # fmt: skip
    return {"single_steps_per_s": single, "sizes": rows}


def _remote_vector_client(args: tuple[list[int], str, float, int]) -> float:
    """Environment steps/s of one vector of `num_envs` spread over the servers on `ports`, through the protocol's
    `reset_many` / `step_many` (one message per server a step, and one `reset_many` per server with an ended
    round: the next-step auto-reset an agent's `RemoteVecEnv` does), random actions, resets counted."""
    ports, task, seconds, num_envs = args
    from protocol import Client

    clients = [Client("127.0.0.1", port, name="bench") for port in ports]
    shares = [range(i, num_envs, len(ports)) for i in range(len(ports))]
    rng = np.random.default_rng(0)
    seed = 0
    try:
        for client, share in zip(clients, shares, strict=True):
            client.request("reset_many", task=task, seeds=[seed + i for i in share])
        seed += num_envs

        def step() -> tuple[int, float]:
            nonlocal seed
            actions = [ACTIONS[a] for a in rng.choice(4, num_envs, p=POLICY)]
            ids = [
                c.send("step_many", actions=[actions[i] for i in share])
                for c, share in zip(clients, shares, strict=True)
            ]
            for client, request_id in zip(clients, ids, strict=True):
                r = client.receive(request_id)
                ended = [i for i, (te, tr) in enumerate(zip(r["terminated"], r["truncated"], strict=True)) if te or tr]
                if ended:
                    client.request("reset_many", task=task, seeds=list(range(seed, seed + len(ended))), indices=ended)
                    seed += len(ended)
            return num_envs, 0.0

        rate, _ = _windows(step, seconds, count_resets=True)
        return rate
    finally:
        for client in clients:
            client.close()


@contextlib.contextmanager
def served(workers: int = 1) -> Iterator[tuple[str, int]]:
    """`simulator-server serve` with `workers` processes on a free loopback port, for a bench: its address,
    and the server stopped afterwards."""
    cmd = [sys.executable, "-m", "simulator_server.cli", "serve", "--port", "0", "--workers", str(workers)]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        host, port = server.stdout.readline().split()[-1].rsplit(":", 1)
        yield host, int(port)
    finally:
        server.terminate()
        server.wait(timeout=10)


def over_tcp(task: str, seconds: float, clients: int, workers: int, vector_envs: int = 0) -> float:
    """Total steps/s over TCP with `clients` client processes against a server with `workers` processes;
    each client a vector of `vector_envs` environments (`reset_many` / `step_many`) (auto-resets counted) if given."""
    with served(workers) as (_, port), mp.get_context("spawn").Pool(clients) as pool:
        if vector_envs:
            rates = pool.map(_remote_vector_client, [([port], task, seconds, vector_envs)] * clients)
        else:
            rates = pool.map(_tcp_client, [(port, task, seconds, 17 + i) for i in range(clients)])
    return float(sum(rates))


def over_tcp_spread(task: str, seconds: float, servers: int, vector_envs: int = 16) -> float:
    """Steps/s of one vector of `vector_envs` environments (`step_many`) spread over `servers` simulator processes
    (one session each, stepped at the same time), auto-resets counted, the client in its own process."""
    with contextlib.ExitStack() as stack, mp.get_context("spawn").Pool(1) as pool:
        ports = [stack.enter_context(served(1))[1] for _ in range(servers)]
        return float(pool.apply(_remote_vector_client, ((ports, task, seconds, vector_envs),)))


def vizdoom(seconds: float, width: int = 160, height: int = 120) -> float | None:
    """The baseline: ViZDoom's `basic` scenario at `width` x `height` RGB, one random button a step, the frame
    fetched every step and new episodes counted (as our "with resets" figure). None without `vizdoom`
    (`pip install vizdoom`; not a dependency of the project)."""
    try:
        import vizdoom as vzd
    except ImportError:
        return None
    import os
    import tempfile

    # ViZDoom writes its .ini and a _vizdoom/ folder into the working directory, at init and at close
    with tempfile.TemporaryDirectory() as scratch, contextlib.chdir(scratch):
        game = vzd.DoomGame()
        game.load_config(os.path.join(vzd.scenarios_path, "basic.cfg"))
        game.set_window_visible(False)
        game.set_screen_resolution(getattr(vzd.ScreenResolution, f"RES_{width}X{height}"))
        game.set_screen_format(vzd.ScreenFormat.RGB24)
        game.init()
        buttons = [list(b) for b in np.eye(game.get_available_buttons_size(), dtype=int)]
        rng = np.random.default_rng(0)
        game.new_episode()

        def step() -> tuple[int, float]:
            for b in rng.integers(len(buttons), size=64):
                if game.is_episode_finished():
                    game.new_episode()
                game.make_action(buttons[b])
                state = game.get_state()
                if state is not None:
                    state.screen_buffer.shape  # noqa: B018 - the frame is fetched, as an agent would
            return 64, 0.0

        try:
            rate, _ = _windows(step, seconds, count_resets=True)
        finally:
            game.close()
    return rate


def main(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark, print a line per task, and return the figures."""
    results: dict[str, Any] = {"tasks": {}}
    doom = vizdoom(args.seconds)
    results["vizdoom_160x120"] = doom
    print(
        "ViZDoom basic, 160x120, with resets: "
        + ("not installed (pip install vizdoom)" if doom is None else f"{doom:6.0f} steps/s"),
        flush=True,
    )
    base = WorldConfig()
    big = replace_nested(base, camera={"width": 160, "height": 120})
    for task in args.tasks.split(","):
        row = in_process(task, args.seconds, base)
        large = in_process(task, args.seconds, big)
        row["steps_per_s_160x120"] = large["steps_per_s"]
        row["steps_per_s_with_resets_160x120"] = large["steps_per_s_with_resets"]
        row["vector16_steps_per_s"] = vector(task, args.seconds, base)
        row["vector16_vs_single"] = row["vector16_steps_per_s"] / row["steps_per_s_with_resets"]
        row["labelled_steps_per_s"] = labelled(task, args.seconds, base, goal=False)
        row["labelled_goal_steps_per_s"] = labelled(task, args.seconds, base, goal=True)
        if doom:
            row["vs_vizdoom_160x120"] = row["steps_per_s_with_resets"] / doom
            row["vs_vizdoom_160x120_at_160x120"] = row["steps_per_s_with_resets_160x120"] / doom
        line = (
            f"{task:22s} 120x90: {row['steps_per_s_with_resets']:6.0f} steps/s with resets,"
            f" {row['steps_per_s']:6.0f} without | 160x120: {row['steps_per_s_with_resets_160x120']:6.0f},"
            f" {row['steps_per_s_160x120']:6.0f} | render {row['render_us']:4.0f} us  reset {row['reset_ms']:5.2f} ms"
            f" | vector of 16 on every core: {row['vector16_steps_per_s']:6.0f} ({row['vector16_vs_single']:.2f}x)"
            f" | the teacher labelling: {row['labelled_steps_per_s']:6.0f}, with its goal"
            f" {row['labelled_goal_steps_per_s']:6.0f}"
        )
        if doom:
            line += (
                f" | with resets / ViZDoom 160x120: {row['vs_vizdoom_160x120']:.2f}x,"
                f" at 160x120 {row['vs_vizdoom_160x120_at_160x120']:.2f}x"
            )
        if not args.no_tcp:
            row["tcp_1_client"] = over_tcp(task, args.seconds, 1, 1)
            row["tcp_4_clients"] = over_tcp(task, args.seconds, 4, 1)
            row["tcp_4_clients_2_workers"] = over_tcp(task, args.seconds, 4, 2)
            row["tcp_1_vs_in_process"] = row["tcp_1_client"] / row["steps_per_s"]
            row["tcp_vector16"] = over_tcp(task, args.seconds, 1, 1, vector_envs=16)
            row["tcp_vector16_vs_in_process"] = row["tcp_vector16"] / row["vector16_steps_per_s"]
            row["tcp_vector16_2_servers"] = over_tcp_spread(task, args.seconds, 2)
            row["tcp_vector16_2_servers_vs_in_process"] = row["tcp_vector16_2_servers"] / row["vector16_steps_per_s"]
            line += (
                f" | TCP 1 client {row['tcp_1_client']:6.0f} ({row['tcp_1_vs_in_process'] * 100:3.0f}%)"
                f"  4 clients {row['tcp_4_clients']:6.0f}  4 clients/2 workers {row['tcp_4_clients_2_workers']:6.0f}"
                f"  RemoteVecEnv of 16: {row['tcp_vector16']:6.0f} ({row['tcp_vector16_vs_in_process'] * 100:3.0f}%"
                " of in-process)"
                f"  over 2 servers {row['tcp_vector16_2_servers']:6.0f}"
                f" ({row['tcp_vector16_2_servers_vs_in_process'] * 100:3.0f}%)"
            )
        results["tasks"][task] = row
        print(line, flush=True)
    first = args.tasks.split(",")[0]
    scaling = results["vector_scaling"] = {"task": first, **vector_scaling(first, args.seconds, base)}
    print(
        f"native vector env, {first}, against one env ({scaling['single_steps_per_s']:.0f} steps/s, resets"
        " counted), same run:",
        flush=True,
    )
    for n, r in scaling["sizes"].items():
        print(
            f"  N={n:<3d} {r['workers']} process(es): {r['steps_per_s']:6.0f} steps/s = {r['vs_single']:.2f}x"
            f" one env, {r['vs_one_process']:.2f}x the same vector in one process",
            flush=True,
        )
    return results


if __name__ == "__main__":
    # `python -m simulator_server.bench SECONDS OUT.json`: the in-process figures alone, every task at both
    # sizes. It needs only NavigationEnv and the config, so this file copied into an older tree measures that
    # tree with the same code (how BENCHMARKS.md's before/after table was made).
    seconds, out = float(sys.argv[1]), sys.argv[2]
    base = WorldConfig()
    big = replace_nested(base, camera={"width": 160, "height": 120})
    figures = {}
    for name in ("reach_flag", "follow_line", "reach_correct_object", "eat_disks"):
        small, large = in_process(name, seconds, base), in_process(name, seconds, big)
        figures[name] = {**small, **{f"{k}_160x120": v for k, v in large.items()}}
        print(name, {k: round(v, 2) for k, v in figures[name].items()}, flush=True)
    with open(out, "w") as fh:
        json.dump(figures, fh, indent=1)
