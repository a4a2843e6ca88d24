"""The combined comparison: a trained agent against CS-1, NM-1/2/3 and the time-optimal ceiling.

``python -m nm_gym.train.evaluate [--agent NAME_OR_DIR] [--model-file model.zip]
[--env-kwargs JSON_OR_FILE] [--json OUT] [--pareto PNG] [--no-ceiling] [--seed 0]``

The agent runs one deterministic episode in its own env (its config's resolved env
kwargs: the matched set-up's cap, the study's ramp and pose), or with ``--env-kwargs``
on top of them, in any task. The references are computed in the physics of that env
by :mod:`nm_gym.train.references` (cached in-process). The ceiling is
:meth:`nm_gym.baselines.time_optimal.TimeOptimal.ceiling` under the same caps (the env's
joint speed and torque limits and ``max_path_rate``); it is a rest-to-rest plan
*without* the env's quintic start/stop ramp, so it bounds the ramped task loosely.

A task-family agent (set-up ``tasks``, e.g. ``--agent generalist``) runs on the one task
``--env-kwargs '{"task": {...}}'`` names (a :meth:`nm_gym.tasks.Task.to_dict`), next to
that task's CS, NM-3, NM-p* and ramp-aware ceiling
(:func:`nm_gym.baselines.task_references.task_references`); its JSON has the same keys.

In the agent's own task the result goes to ``results/learned.json`` (the metric keys
of :data:`nm_gym.envs.circle_tracking.EPISODE_METRICS`) and ``results/pareto.png`` is
redrawn from the reproduction's ``results/pareto.json`` with the learned point; with
``--env-kwargs`` nothing is written unless ``--json`` / ``--pareto`` say where. Bad
input (an unreadable file, an invalid env kwarg, an output that cannot be written, a
model that does not fit the agent's config) exits 2 with its message, before any run.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from nm_gym.outputs import check_output_file
from nm_gym.baselines.study import STUDY_CS_RATE_RAD_S
from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.train.agent import SHIPPED_AGENT, load_agent
from nm_gym.train.references import NM_CASES, cs_metrics, nm_case, nm_power_star
from nm_gym.train.setups import cap_of

DEFAULT_JSON = Path("results/learned.json")
DEFAULT_PARETO = Path("results/pareto.png")
# Source of a message: these references are computed in this process, never read from a file.
REFERENCE_SOURCE = "nm_gym.train.references (computed in the evaluated env's physics)"
TASK_REFERENCE_SOURCE = "nm_gym.baselines.task_references.task_references (the task's CS, NM-3, NM-p* and ramp-aware ceiling, in its env)"


def reference_source(ev: Evaluation) -> str:
    """Where an evaluation's references come from (a task-family agent's are its task's)."""
    return TASK_REFERENCE_SOURCE if ev.agent.get("setup") == "tasks" else REFERENCE_SOURCE


@dataclass
class AgentEvalSettings:
    """Settings of ``python -m nm_gym.train.evaluate``.

    Attributes:
        agent: agent directory or shipped agent name (``train/agents/<name>``).
        model_file: model zip inside it.
        env_kwargs: env kwargs on top of the agent's own (empty: the agent's task).
        json_out: JSON file to write (empty: none).
        pareto_out: Pareto PNG to redraw with the learned point, from the ``pareto.json``
            next to it (empty: none; only in the study's physics).
        ceiling: compute the time-optimal ceiling (toppra, a few seconds).
        seed: reset seed of the episode.
        search_file: a results JSON of :mod:`nm_gym.baselines.search`: its best schedule is
            run in the agent's env as the reference ``search`` (empty: none; not for a
            task-family agent).
    """

    agent: str = SHIPPED_AGENT
    model_file: str = "model.zip"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    json_out: str = str(DEFAULT_JSON)
    pareto_out: str = str(DEFAULT_PARETO)
    ceiling: bool = True
    nm_power: bool = True
    seed: int = 0
    search_file: str = ""


@dataclass
class Evaluation:
    """Result of :func:`evaluate_agent`.

    Attributes:
        agent: metrics of the agent's episode (:data:`EPISODE_METRICS` plus joints and flags).
        references: ``{case: {"rule", "rate_rad_s", "b", *metrics}}`` for CS-1, NM-1, NM-2, NM-3.
        ceiling_m: time-optimal ceiling distance (Metres) or ``None``.
        cap: ``{"metric": ..., "value": ...}`` of the set-up, or ``None``.
        env_kwargs: the kwargs of the env the agent ran in.
        ratios: distance ratios of the agent to CS-1, NM-3 and the ceiling.
    """

    agent: dict[str, Any]
    references: dict[str, dict[str, Any]]
    ceiling_m: float | None
    ramp_aware_ceiling_m: float | None
    cap: dict[str, Any] | None
    env_kwargs: dict[str, Any]
    ratios: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def references_for(env_kwargs: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """CS-1 and NM-1/2/3 in the physics of ``env_kwargs`` (:mod:`nm_gym.train.references`, cached)."""
    refs: dict[str, dict[str, Any]] = {
        "CS-1": {"rule": "cs", "rate_rad_s": STUDY_CS_RATE_RAD_S, "b": None, **cs_metrics(env_kwargs).to_dict()}
    }
    for case in NM_CASES:
        b, metrics = nm_case(case, env_kwargs)
        refs[case] = {"rule": "nm", "rate_rad_s": None, "b": b, **metrics.to_dict()}
    return refs


def time_optimal_ceiling_m(env_kwargs: Mapping[str, Any]) -> float:
    """Time-optimal rest-to-rest distance (Metres) in the env's duration under its caps.

    The planner and the caps are those of the env (``TimeOptimal.from_params``,
    ``Caps.from_params``: its circle, pose, model, control step, joint speed and torque
    limits and ``max_path_rate``). No ramp.
    """
    from nm_gym.baselines.time_optimal import Caps, TimeOptimal

    params = EnvParams.from_kwargs(env_kwargs)
    return float(TimeOptimal.from_params(params).ceiling(params.duration, Caps.from_params(params)))


def ramp_aware_ceiling_m(env_kwargs: Mapping[str, Any]) -> float | None:
    """The fair ceiling (Metres): the time-optimal plan under the env's own ramps, run in the env.

    :func:`nm_gym.baselines.time_optimal.ramp_aware_ceiling` under the env's caps: the
    distance of the run that keeps them. ``None`` when the env has no ramp.
    """
    from nm_gym.baselines.time_optimal import ramp_aware_ceiling

    params = EnvParams.from_kwargs(env_kwargs)
    if not params.ramp or params.ramp_time <= 0.0:
        return None
    _, executed = ramp_aware_ceiling(params, execute_ramp_free=False).fair
    return float(executed["distance_m"])


def is_study_physics(env_kwargs: Mapping[str, Any]) -> bool:
    """The env's physics and action range are the study's (the defaults of :class:`EnvParams`)."""
    return EnvParams.from_kwargs(env_kwargs).physics_kwargs() == EnvParams().physics_kwargs()


def evaluate_agent(settings: AgentEvalSettings) -> Evaluation:
    """Run the agent's deterministic episode and gather the comparison.

    Raises:
        NmGymError: a missing agent file, a model that does not fit its config, or an
            invalid env kwarg.
    """
    agent = load_agent(settings.agent, settings.model_file)
    if agent.config.setup == "tasks":
        return evaluate_task_agent(agent, settings)
    env_kwargs = {**agent.config.env_kwargs, **settings.env_kwargs}
    EnvParams.from_kwargs(env_kwargs)
    metrics = agent.evaluate(seed=settings.seed, **settings.env_kwargs).to_dict()
    refs = references_for(env_kwargs)
    ceiling = time_optimal_ceiling_m(env_kwargs) if settings.ceiling else None
    ramp_ceiling = ramp_aware_ceiling_m(env_kwargs) if settings.ceiling else None
    cap = cap_of(agent.config.setup, env_kwargs)
    if settings.nm_power and cap is not None and cap[0] == "peak_joint_torque_nm":
        p, k, nm_p = nm_power_star(env_kwargs)
        refs["NM-p*"] = {"rule": "nm-p", "rate_rad_s": None, "b": None, "p": p, "k": k, **nm_p.to_dict()}
    if settings.search_file:
        from nm_gym.baselines.search import run_best_schedule

        schedule, searched = run_best_schedule(settings.search_file, env_kwargs)
        refs["search"] = {"rule": "search", "rate_rad_s": None, "b": None, "p": schedule["p"], "k": schedule["k"], "file": settings.search_file, **searched.to_dict()}
    ratios = {
        "distance_vs_cs1": metrics["distance_m"] / refs["CS-1"]["distance_m"],
        "distance_vs_nm3": metrics["distance_m"] / refs["NM-3"]["distance_m"],
    }
    if "NM-p*" in refs:
        ratios["distance_vs_nm_p_star"] = metrics["distance_m"] / refs["NM-p*"]["distance_m"]
    if "search" in refs:
        ratios["distance_vs_search"] = metrics["distance_m"] / refs["search"]["distance_m"]
    if ceiling:
        ratios["distance_vs_ceiling"] = metrics["distance_m"] / ceiling
    if ramp_ceiling:
        ratios["distance_vs_ramp_aware_ceiling"] = metrics["distance_m"] / ramp_ceiling
    return Evaluation(
        agent={"name": str(agent.path.name), "setup": agent.config.setup, **metrics},
        references=refs,
        ceiling_m=ceiling,
        ramp_aware_ceiling_m=ramp_ceiling,
        cap=None if cap is None else {"metric": cap[0], "value": cap[1]},
        env_kwargs=env_kwargs,
        ratios=ratios,
    )


def evaluate_task_agent(agent: Any, settings: AgentEvalSettings) -> Evaluation:
    """A task-family agent (set-up ``tasks``) on one task, next to that task's references.

    The task is ``settings.env_kwargs["task"]`` (a :meth:`nm_gym.tasks.Task.to_dict`; other
    keys are the family env's base arguments). The references are those of
    :func:`nm_gym.baselines.task_references.task_references` for the task: CS at the study's
    rate, NM-3 (NM calibrated to the task's cap), NM-p* (the study's p*, ``k`` the largest
    that keeps every limit of the task's env) and the ramp-aware time-optimal ceiling.

    Raises:
        NmGymError: no task given, or a bad task.
    """
    from nm_gym.baselines.task_references import ReferenceSettings, ceiling_distance_m, study_nm_power, task_references
    from nm_gym.tasks import Task
    from nm_gym.train.setups import check_tasks_env_kwargs

    if settings.search_file:
        raise NmGymError("--search runs one task's schedule; a task-family agent is compared with its task's own references")
    task_dict = settings.env_kwargs.get("task", agent.config.env_kwargs.get("task"))
    if task_dict is None:
        raise NmGymError('a task-family agent runs on one task: --env-kwargs \'{"task": {...}}\' (a nm_gym.tasks.Task dict)')
    env_kwargs = check_tasks_env_kwargs({**agent.config.env_kwargs, **settings.env_kwargs})
    task = Task.from_dict(task_dict)
    metrics = agent.evaluate(seed=settings.seed, **settings.env_kwargs).to_dict()
    p_star = float(study_nm_power().p) if settings.nm_power else None
    row = task_references(task, ReferenceSettings(ceiling=settings.ceiling, nm_power_p=p_star))
    refs: dict[str, dict[str, Any]] = {
        "CS-1": {"rule": "cs", "rate_rad_s": row["cs"]["rate_rad_s"], "b": None, **row["cs"]},
        "NM-3": {"rule": "nm", "rate_rad_s": None, "b": row["nm3"].get("b"), **row["nm3"].get("in_task_env", row["nm3"])},
    }
    nm_p = row.get("nm_power")
    if nm_p is not None and nm_p.get("k") is not None:
        refs["NM-p*"] = {"rule": "nm-p", "rate_rad_s": None, "b": None, "p": nm_p["p"], "k": nm_p["k"], **nm_p["in_task_env"]}
    ceiling = ceiling_distance_m(row) if settings.ceiling else None
    ratios = {"distance_vs_cs1": metrics["distance_m"] / refs["CS-1"]["distance_m"]}
    for name, key in (("NM-3", "distance_vs_nm3"), ("NM-p*", "distance_vs_nm_p_star")):
        if name in refs and refs[name].get("distance_m"):
            ratios[key] = metrics["distance_m"] / refs[name]["distance_m"]
    if ceiling:
        ratios["distance_vs_ramp_aware_ceiling"] = metrics["distance_m"] / ceiling
    return Evaluation(
        agent={"name": str(agent.path.name), "setup": agent.config.setup, **metrics},
        references=refs,
        ceiling_m=None,
        ramp_aware_ceiling_m=ceiling,
        cap={"metric": "peak_joint_torque_nm", "value": task.torque_cap_nm},
        env_kwargs=env_kwargs,
        ratios=ratios,
    )


def format_evaluation(ev: Evaluation) -> str:
    """A Markdown table: the agent next to the references and the ceiling."""
    head = "| case | distance [m] | peak joint speed [rad/s] | peak joint torque [N m] | work [J] | max tracking error [m] | min abs det J [m^3] |"
    lines = [head, "|" + "---|" * 7]
    rows = [*ev.references.items(), (f"learned ({ev.agent['name']})", ev.agent)]
    for name, m in rows:
        lines.append(
            f"| {name} | {m['distance_m']:.3f} | {m['peak_joint_speed_rad_s']:.3f} | {m['peak_joint_torque_nm']:.4f} | "
            f"{m['work_j']:.3f} | {m['max_tracking_error_m']:.2e} | {m['min_abs_det_j']:.4f} |"
        )
    if ev.ceiling_m is not None:
        lines.append(f"| time-optimal ceiling (no ramp) | {ev.ceiling_m:.3f} | | | | | |")
    if ev.ramp_aware_ceiling_m is not None:
        lines.append(f"| time-optimal ceiling (the env's ramps) | {ev.ramp_aware_ceiling_m:.3f} | | | | | |")
    out = "\n".join(lines)
    if ev.cap is not None:
        out += f"\n\ncap: {ev.cap['metric']} <= {ev.cap['value']:.6f}; agent's: {ev.agent[ev.cap['metric']]:.6f}"
    out += "\nratios: " + ", ".join(f"{k} = {v:.3f}" for k, v in ev.ratios.items())
    out += f"\nreferences: {reference_source(ev)}"
    return out


def learned_json(ev: Evaluation) -> dict[str, Any]:
    """The content of ``results/learned.json``: the metric keys first, then the context."""
    return {
        "learned": {k: ev.agent[k] for k in EPISODE_METRICS} | {k: v for k, v in ev.agent.items() if k not in EPISODE_METRICS},
        "cap": ev.cap,
        "ceiling_m": ev.ceiling_m,
        "ramp_aware_ceiling_m": ev.ramp_aware_ceiling_m,
        "ratios": ev.ratios,
        "references": {
            c: {k: m[k] for k in ("rule", "rate_rad_s", "b", "p", "k", "file", *EPISODE_METRICS) if k in m}
            for c, m in ev.references.items()
        },
        "reference_source": reference_source(ev),
        "env_kwargs": ev.env_kwargs,
    }


def add_to_pareto(ev: Evaluation, out: str | Path) -> Path | None:
    """Redraw ``out`` from the ``pareto.json`` next to it with the agent's point added.

    Only when the agent ran in the study's physics (the plot's families ran there) and
    ``python -m nm_gym.baselines.reproduce`` has written ``pareto.json`` there.

    Returns:
        The written PNG, or ``None`` when there was nothing to draw on.
    """
    from nm_gym.baselines.plots import ParetoPoint, plot_pareto_from_json

    out = Path(out)
    data = out.parent / "pareto.json"
    if not data.is_file() or ev.agent.get("setup") == "tasks" or not is_study_physics(ev.env_kwargs):
        return None
    return plot_pareto_from_json(data, out, [ParetoPoint.styled("learned", ev.agent)])


def parse_env_kwargs(text: str) -> dict[str, Any]:
    """``--env-kwargs``: a JSON object, or the path of a file holding one.

    Raises:
        NmGymError: an unreadable file (named), invalid JSON, or not a JSON object.
    """
    source = "--env-kwargs"
    if not text.lstrip().startswith("{"):
        path = text
        try:
            text = Path(path).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise NmGymError(f"cannot read the --env-kwargs file {path!r}: {getattr(exc, 'strerror', None) or exc}") from exc
        source = f"--env-kwargs file {path!r}"
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise NmGymError(f"{source} is not valid JSON ({exc}): {text!r}") from exc
    if not isinstance(value, dict):
        raise NmGymError(f"{source} must be a JSON object of env keyword arguments, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m nm_gym.train.evaluate``."""
    d = AgentEvalSettings()
    p = argparse.ArgumentParser(prog="python -m nm_gym.train.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--agent", default=d.agent, help="agent or run directory, or a shipped agent's name")
    p.add_argument("--model-file", default=d.model_file, help="model zip inside the agent directory")
    p.add_argument("--env-kwargs", default="", help="env kwargs on top of the agent's: a JSON object or a JSON file")
    p.add_argument("--json", dest="json_out", default=None, help=f"JSON output ('' for none; default: {d.json_out} in the agent's own task)")
    p.add_argument("--pareto", dest="pareto_out", default=None, help=f"Pareto PNG to redraw ('' for none; default: {d.pareto_out} in the agent's own task)")
    p.add_argument("--no-ceiling", dest="ceiling", action="store_false", help="skip the time-optimal ceiling")
    p.add_argument(
        "--no-nm-power", dest="nm_power", action="store_false", help="skip NM-p*, the best power law under the cap"
    )
    p.add_argument("--seed", type=int, default=d.seed, help="reset seed of the episode")
    p.add_argument("--search", dest="search_file", default=d.search_file, help="also run this search results file's best schedule (nm_gym.baselines.search)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry; returns 0, or exits 2 on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        env_kwargs = parse_env_kwargs(args.env_kwargs) if args.env_kwargs else {}
        own_task = not env_kwargs
        settings = AgentEvalSettings(
            agent=args.agent,
            model_file=args.model_file,
            env_kwargs=env_kwargs,
            json_out=args.json_out if args.json_out is not None else (str(DEFAULT_JSON) if own_task else ""),
            pareto_out=args.pareto_out if args.pareto_out is not None else (str(DEFAULT_PARETO) if own_task else ""),
            ceiling=args.ceiling,
            nm_power=args.nm_power,
            seed=args.seed,
            search_file=args.search_file,
        )
        for option, path in (("--json", settings.json_out), ("--pareto", settings.pareto_out)):
            if path:
                check_output_file(option, path)
        if settings.search_file:
            from nm_gym.baselines.search import best_schedule

            best_schedule(settings.search_file)  # a bad --search file fails before any run
        ev = evaluate_agent(settings)
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_evaluation(ev))
    if settings.json_out:
        out = Path(settings.json_out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(learned_json(ev), indent=2, default=float) + "\n")
        print(f"wrote {out}")
    if settings.pareto_out:
        pareto = add_to_pareto(ev, settings.pareto_out)
        if pareto is not None:
            print(f"wrote {pareto}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
