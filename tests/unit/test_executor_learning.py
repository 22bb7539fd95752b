"""Executor core: GMR against a direct numerical check and a known function, BIC, safety refusals, plans,
and a learned Press executed on the real MuJoCo cell reproducing the demonstrated force."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from lab.offline import TaughtSkill, execute_plans, learn_skills, learned_plans
from services.executor.execution import Execution, Observation
from services.executor.learning import Demo, Mixture, fit_bic, gmr, learn_skill, pushed_as_shown
from services.executor.plan import RATE_HZ, SkillPlan, lead_targets, plan_graph, plan_skill, transition
from services.executor.safety import Limits, SafetyError, check_speeds, check_step, check_workspace
from services.graph_store.samples import slice_samples
from services.sensor_sim.runner import CellRunner
from shared.recording import Recording


def _mixture(rng: np.random.Generator, k: int, d: int) -> Mixture:
    a = rng.normal(size=(k, d, d))
    cov = a @ a.transpose(0, 2, 1) + 0.3 * np.eye(d)
    w = rng.uniform(0.2, 1.0, k)
    return Mixture(w / w.sum(), rng.normal(size=(k, d)) * 2, cov)


def test_gmr_equals_numerical_conditional_expectation():
    """E[y | x] by integrating the joint density over a fine y grid, for a 2-D and a 3-D mixture."""
    rng = np.random.default_rng(1)
    for d in (2, 3):
        mix = _mixture(rng, 3, d)
        xs = np.array([-1.5, 0.0, 0.7, 2.0])
        mean, cov = gmr(mix, xs)
        axis = np.linspace(-25, 25, 401 if d == 3 else 20001)
        grid = np.stack(np.meshgrid(*[axis] * (d - 1), indexing="ij"), -1).reshape(-1, d - 1)
        for x, m, c in zip(xs, mean, cov, strict=True):
            pts = np.column_stack([np.full(len(grid), x), grid])
            dens = sum(w * multivariate_normal(mu, s).pdf(pts)
                       for w, mu, s in zip(mix.weights, mix.means, mix.covariances, strict=True))
            e = (grid * dens[:, None]).sum(0) / dens.sum()
            dev = grid - e
            var = (dev[:, :, None] * dev[:, None, :] * dens[:, None, None]).sum(0) / dens.sum()
            assert np.allclose(m, e, atol=1e-3 if d == 3 else 1e-6)
            assert np.allclose(c, var, atol=5e-3 if d == 3 else 1e-5)


@pytest.mark.slow
def test_gmr_recovers_a_known_function():
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 1, 2000)
    y = np.sin(2 * np.pi * t) + rng.normal(0, 0.03, len(t))
    gmm, _ = fit_bic(np.column_stack([t, y]), max_components=12)
    grid = np.linspace(0.05, 0.95, 50)
    mean, _ = gmr(Mixture.from_sklearn(gmm), grid)
    assert np.max(np.abs(mean[:, 0] - np.sin(2 * np.pi * grid))) < 0.08


def _demo(xy: np.ndarray, duration: float) -> Demo:
    n = len(xy)
    pose = np.column_stack([xy, np.full(n, 0.2), np.tile([0.0, 1.0, 0.0, 0.0], (n, 1))])
    return Demo(np.linspace(0, duration, n), pose, np.zeros((n, 3)), np.full(n, -1))


def test_bic_picks_more_components_for_a_more_complex_motion():
    s = np.linspace(0, 1, 300)
    line = np.column_stack([0.3 + 0.2 * s, 0.1 * s])
    wiggle = np.column_stack([0.3 + 0.2 * s, 0.05 * np.sin(6 * np.pi * s)])
    simple, complex_ = learn_skill("move", [_demo(line, 6.0)]), learn_skill("move", [_demo(wiggle, 6.0)])
    assert simple.n_components < complex_.n_components
    assert complex_.n_components >= 4
    pose, _ = complex_.reference(s)
    err = pose[:, 1] - wiggle[:, 1]
    assert np.sqrt(np.mean(err ** 2)) < 0.012, "the reference follows the demonstration (amplitude 0.05 m)"


def test_several_demonstrations_are_time_normalised_and_averaged():
    s = np.linspace(0, 1, 150)
    a = _demo(np.column_stack([0.3 + 0.2 * s, 0.00 + 0 * s]), 2.0)
    b = _demo(np.column_stack([0.3 + 0.2 * s[::2], 0.02 + 0 * s[::2]]), 1.0)  # twice as fast
    skill = learn_skill("move", [a, b])
    assert skill.n_demos == 2 and skill.duration == pytest.approx(1.5)
    pose, _ = skill.reference(np.array([0.5]))
    assert pose[0, 0] == pytest.approx(0.4, abs=2e-3) and pose[0, 1] == pytest.approx(0.01, abs=3e-3)


def test_a_replay_pushes_where_the_demonstrations_did():
    """Two Press demonstrations push straight down (one of them twice as long), the replay as hard but
    leaning 30 degrees: the replay keeps its magnitude, points down, and is left as it is where either
    hardly pushes."""
    def press(duration: float, f: np.ndarray) -> Demo:
        t = np.arange(len(f)) * duration / (len(f) - 1)
        return Demo(t, np.tile([0.5, 0.0, 0.1, 1, 0, 0, 0], (len(f), 1)), f, np.ones(len(f)))

    n = 50
    ramp = np.concatenate([np.linspace(0, 10, 10), np.full(n - 20, 10.0), np.linspace(10, 0, 10)])
    down = np.column_stack([0 * ramp, 0 * ramp, ramp])
    lean = np.column_stack([ramp * np.sin(np.pi / 6), 0 * ramp, ramp * np.cos(np.pi / 6)]) * 1.2
    demos = [press(1.0, down), press(2.0, down[np.linspace(0, n - 1, 2 * n).astype(int)])]
    replay = press(1.5, lean)
    out = pushed_as_shown(replay, demos)
    norm = np.linalg.norm(out.force, axis=1)
    assert np.allclose(norm, np.linalg.norm(lean, axis=1))
    strong = norm > 3.0
    assert np.allclose(out.force[strong, :2], 0.0, atol=1e-9) and np.all(out.force[strong, 2] > 0)
    weak = np.linalg.norm(lean, axis=1) <= 2.0
    assert weak.any() and np.array_equal(out.force[weak], lean[weak])
    assert np.array_equal(out.pose, replay.pose) and np.array_equal(out.t, replay.t)


def test_safety_refuses_outside_workspace_and_too_fast():
    lim = Limits()
    q = np.array([0.0, 1.0, 0.0, 0.0])
    check_workspace(np.array([0.4, 0.0, 0.2]), lim)
    with pytest.raises(SafetyError, match="outside the workspace"):
        check_workspace(np.array([0.4, 0.0, 0.9]), lim)
    with pytest.raises(SafetyError, match="1.7 m/s"):
        check_step(np.array([0.4, 0, 0.2]), q, np.array([0.43, 0, 0.2]), q, 0.01, lim)  # 3 m/s
    check_step(np.array([0.4, 0, 0.2]), q, np.array([0.41, 0, 0.2]), q, 0.01, lim)  # 1 m/s
    reduced = Limits(reduced=True)
    with pytest.raises(SafetyError, match="reduced-mode limit is 0.25"):
        check_speeds(np.array([0.0, 0.01]), np.array([[0.4, 0, 0.2, *q], [0.405, 0, 0.2, *q]]), reduced)
    assert lim.allowed_force(False) == 20.0 and lim.allowed_force(True, 30.0) == 45.0


def test_plans_respect_the_speed_limit_and_transitions_lift():
    s = np.linspace(0, 1, 100)
    fast = learn_skill("move", [_demo(np.column_stack([0.2 + 0.4 * s, 0 * s]), 0.5)])  # ~1.5 m/s peak
    reduced = Limits(reduced=True)
    plan = plan_skill(0, fast, reduced)
    assert plan.slowed > 3
    check_speeds(plan.t, plan.pose, reduced)
    # the slow-down is said, with the taught speed and the limit
    assert len(plan.warnings) == 1 and plan.warnings[0].startswith(f"skill 1 (Move): runs {plan.slowed:.2f}x "
                                                                    "slower than taught (the taught ")
    assert "m/s is above 90% of the reduced-mode speed limit 0.25 m/s" in plan.warnings[0]
    assert plan_skill(0, fast, Limits()).warnings == (), "within the normal-mode limit: nothing changed"
    start = np.array([0.4, 0.2, 0.05, 0.0, 1.0, 0.0, 0.0])
    move = transition(0, "move", start, plan.pose[0], reduced)
    assert move.pose[:, 2].max() > 0.05 + 0.04, "a far transition goes over, not through, the table"
    with pytest.raises(SafetyError, match="skill 1 .*outside the workspace"):
        plan_graph([(0, "move", plan)], np.array([0.4, 0.2, 0.7, 0, 1, 0, 0]), reduced)


def test_execution_stops_on_force_outside_contact_skills():
    s = np.linspace(0, 1, 100)
    skill = learn_skill("move", [_demo(np.column_stack([0.3 + 0.1 * s, 0 * s]), 2.0)])
    plan = plan_skill(0, skill, Limits())
    ex = Execution([plan], Limits())
    pose = plan.pose[0]
    assert ex.update(Observation(0.0, pose, np.zeros(3), -1, 1.0)) is not None
    cmd = ex.update(Observation(0.01, pose, np.array([0.0, 0.0, 25.0]), -1, 1.0))
    assert ex.state == "error" and "25.0 N" in ex.message
    assert cmd is not None and "wrench" not in cmd, "the robot is told to hold without force"
    assert ex.events[-1]["state"] == "error"


@pytest.mark.slow
def test_learned_press_reproduces_the_demonstrated_force_on_the_cell():
    """A stamping demonstration on the real MuJoCo cell; its first skills are learned and executed."""
    runner = CellRunner(seed=5)
    runner.start_demo("stamping", 5)
    rec = Recording.from_messages(runner.run_demo())
    truth = rec.truth[:4]
    assert [t["label"] for t in truth] == ["move", "pick", "move", "press"]
    skills = [TaughtSkill(i, t["label"], [slice_samples(rec, t["t_start"], t["t_end"])]) for i, t in enumerate(truth)]
    runner.reset_objects()
    learned = learn_skills(skills)
    ex, messages = execute_plans(runner, learned_plans(learned, Limits()), Limits())
    assert ex.state == "done", ex.message
    assert runner.cell.held == "stamp"
    out = Recording.from_messages(messages)
    press = next(s for s in ex.spans if s.label == "press" and s.kind == "contact")
    from services.executor.learning import demos_from_samples
    f = np.linalg.norm(demos_from_samples(slice_samples(out, press.t_start, press.t_end))[0].force, axis=1)
    executed = f[f > 2.0].mean()
    assert executed == pytest.approx(learned[3].force_mean, rel=0.2)


def test_a_press_pushes_along_one_line_where_it_pushes():
    """A demonstrated Press whose tool drifted 6 mm sideways while the push rose (the compliance of the part
    and the hand): the plan keeps the targets on the push's line while it pushes, and starts and ends where
    the demonstration did (the same push makes the same drift by itself)."""
    from services.executor.plan import PUSH_N, along_push, plan_reference

    t = np.linspace(0.0, 2.0, 201)
    push = 15.0 * np.clip(np.minimum(t - 0.5, 1.7 - t) / 0.2, 0.0, 1.0)  # rises from 0.5 s, falls by 1.7 s
    pose = np.tile([0.45, 0.0, 0.10, 0.0, 1.0, 0.0, 0.0], (len(t), 1))
    pose[:, 2] -= 0.003 * np.clip((t - 0.4) / 0.4, 0, 1)  # a little way down into the push
    pose[:, 0] += 0.006 * np.clip((t - 0.5) / 0.6, 0, 1) * (t < 1.7)  # the drift while it pushes
    force = np.zeros((len(t), 3))
    force[:, 2] = push  # the surface pushes the tool up
    plan = plan_reference(0, "press", "contact", t, pose, force, Limits())
    f = np.stack([np.interp(plan.t, t, force[:, i]) for i in range(3)], 1)
    pushing = np.linalg.norm(f, axis=1) > PUSH_N
    x = plan.pose[:, 0]
    assert np.ptp(x[pushing]) < 1e-6, "no sideways motion while it pushes"
    assert x[0] == pytest.approx(0.45) and x[-1] == pytest.approx(0.45)
    assert plan.pose[pushing, 2].min() == pytest.approx(0.097, abs=1e-4), "along the push it goes as shown"
    assert np.array_equal(along_push(pose[:, :3], np.zeros_like(force)), pose[:, :3]), "no push: unchanged"
    slide = plan_reference(0, "slide", "contact", t, pose, force, Limits())
    assert np.ptp(slide.pose[:, 0]) > 0.005, "a Slide keeps its motion along the surface"


def test_a_press_on_a_loose_part_holds_where_the_part_seated_the_tool():
    """The assembly's last Press (issue 21, seeds 8, 11, 13): the part, seated by the push's first 0.1 s,
    carries the tool 6 mm sideways and holds it there. The push's line goes through the seated position, not
    through where the push began (5.7 mm beside it: the spring's 4.5 N across the push made the executed
    tool creep back over the part for the whole hold, read as a Slide); a span that begins while pushing
    still starts where it was shown."""
    from services.executor.plan import PUSH_N, plan_reference

    t = np.linspace(0.0, 1.2, 121)
    push = 20.0 * np.clip(np.minimum(t + 0.05, 1.1 - t) / 0.1, 0.0, 1.0)  # 10 N at the span's start
    pose = np.tile([0.45, 0.0, 0.02, 0.0, 1.0, 0.0, 0.0], (len(t), 1))
    pose[:, 0] += 0.006 * np.clip(t / 0.1, 0, 1)  # seated within 0.1 s, then held there
    force = np.zeros((len(t), 3))
    force[:, 2] = push
    plan = plan_reference(0, "press", "contact", t, pose, force, Limits())
    f = np.interp(plan.t, t, push)
    hold = (plan.t > 0.3) & (plan.t < 0.9) & (f > PUSH_N)
    assert np.abs(plan.pose[hold, 0] - 0.456).max() < 1e-3, "held where the part seated the tool"
    assert plan.pose[0, 0] == pytest.approx(0.45, abs=1e-4), "starts where it was shown, though pushing"


def test_a_push_above_the_force_limit_is_limited_and_said():
    """A 200 N demonstrated Press is executed with at most 80 % of the 60 N contact-force stop, and the plan
    says so (the executor puts it on executor/status; before, the clamp was silent)."""
    t = np.linspace(0.0, 1.5, 151)
    pose = np.tile([0.45, 0.0, 0.10, 0.0, 1.0, 0.0, 0.0], (len(t), 1))
    force = np.zeros((len(t), 3))
    force[:, 2] = 200.0 * np.clip(np.minimum(t - 0.3, 1.2 - t) / 0.2, 0.0, 1.0)
    press = learn_skill("press", [Demo(t, pose, force, np.full(len(t), -1))])
    lim = Limits()
    plan = plan_skill(3, press, lim)
    pushed = np.linalg.norm(plan.wrench[:, :3], axis=1).max()
    assert pushed == pytest.approx(0.8 * lim.max_contact_force, rel=1e-6)
    assert len(plan.warnings) == 1, plan.warnings
    w = plan.warnings[0]
    assert w.startswith("skill 4 (Press): the taught 2") and "N push is limited to 48 N" in w, w
    assert "60 N" in w and len(w) <= 300
    chained = plan_graph([(3, "press", plan)], plan.pose[0], lim)
    assert [x for p in chained for x in p.warnings] == [w], "the chained plans keep the warning once"
    gentle = plan_skill(3, learn_skill("press", [Demo(t, pose, force * 0.1, np.full(len(t), -1))]), lim)
    assert gentle.warnings == (), "a 20 N push is executed as taught"


def test_a_plan_whose_lead_would_pass_the_speed_limit_is_slowed_not_refused():
    """The targets lead the tool by its impedance lag (`lead_targets`); where the reference speeds up sharply
    that lead makes them faster than the reference, which itself keeps to 90 % of the limit. The chained plan
    is slowed further (and says so) instead of being refused for the executor's own compensation."""
    reduced = Limits(reduced=True)
    t = np.arange(0, 1.5, 1 / RATE_HZ)
    x = 0.3 + 0.85 * reduced.speed * np.clip(t - 0.2, 0.0, None)  # at rest, then at once at 85 % of the limit
    q = np.array([0.0, 1.0, 0.0, 0.0])
    pose = np.column_stack([x, 0 * t, 0.2 + 0 * t, np.tile(q, (len(t), 1))])
    plan = SkillPlan(0, "move", "motion", t, pose, None, None, 20.0)
    check_speeds(plan.t, plan.pose, reduced)  # the reference itself is within the limit
    with pytest.raises(SafetyError):
        check_speeds(plan.t, lead_targets(plan).pose, reduced)  # its led targets are not
    (chained,) = plan_graph([(0, "move", plan)], pose[0], reduced)
    check_speeds(chained.t, chained.pose, reduced)
    assert chained.slowed > 1.0 and chained.duration > plan.duration
    assert len(chained.warnings) >= 1 and "skill 1 (Move): runs" in chained.warnings[0]
    assert "led by the robot's impedance lag" in chained.warnings[0]


def test_a_skill_is_executed_by_its_label_as_the_page_says():
    """InTAP executes a skill by its label (a relabel corrects what the robot does, not only the name), and
    shared.skills.EXECUTION, which the page shows before a relabel that changes it, says the same as the
    executor's rule: the same Press demonstration learned as Press pushes, as Move it only follows the path,
    as Pick it closes the gripper."""
    from services.executor.learning import GRIPPER_COMMAND, skill_kind
    from shared import skills as sk

    for label in sk.SKILLS:
        said = sk.EXECUTION[label]
        assert ("pushes" in said) == (skill_kind(label) == "contact"), label
        assert GRIPPER_COMMAND.get(label) == ("close" if "closes" in said else "open" if "opens" in said else None)
    n = 60
    f = np.column_stack([np.zeros(n), np.zeros(n), np.concatenate([np.linspace(0, 12, 15), np.full(n - 30, 12.0),
                                                                   np.linspace(12, 0, 15)])])
    t = np.linspace(0.0, 1.5, n)
    pose = np.column_stack([np.linspace(0.4, 0.45, n), np.zeros(n), np.full(n, 0.1), np.ones(n), np.zeros((n, 3))])
    demo = Demo(t, pose, f, np.ones(n))
    plans = {label: plan_skill(0, learn_skill(label, [demo]), Limits()) for label in ("press", "move", "pick")}
    assert plans["press"].wrench is not None and np.abs(plans["press"].wrench[:, 2]).max() > 5.0
    assert plans["move"].wrench is None or np.abs(plans["move"].wrench).max() == 0.0
    assert (plans["press"].gripper, plans["move"].gripper, plans["pick"].gripper) == (None, None, "close")
    for plan in plans.values():  # the same taught path, from its start to its end (timed by each kind's model)
        assert np.allclose(plan.pose[[0, -1], :3], [[0.4, 0.0, 0.1], [0.45, 0.0, 0.1]], atol=2e-3), plan.label
    assert sk.execution_change("press", "slide") is None
    assert sk.execution_change("press", "move") == ("as Move the robot follows the taught path; as Press it "
                                                    "follows the taught path and pushes as taught")


def _path_error(executed: Recording, t0: float, t1: float, demo: Demo) -> float:
    """Largest distance (m) between the executed tool path over [t0, t1] and the demonstration's path, both
    on normalised time (the execution may run slower than taught)."""
    mask = (executed.pose_t >= t0) & (executed.pose_t <= t1)
    s_ex = (executed.pose_t[mask] - t0) / (t1 - t0)
    s_demo = demo.t / demo.t[-1]
    shown = np.column_stack([np.interp(s_ex, s_demo, demo.pose[:, i]) for i in range(3)])
    return float(np.linalg.norm(executed.pose[mask, :3] - shown, axis=1).max())


@pytest.mark.slow
def test_a_skill_merged_across_two_demonstrations_replays_both_parts_in_order():
    """RELOAD merges the Move that ends demonstration 1 with the Move that starts demonstration 2 (issue 21:
    learned as two demonstrations of one Move, they averaged into a motion nobody taught). The merged
    skill's samples are the two stretches with the gap between the demonstrations; executed on the MuJoCo
    cell, the robot follows each part as shown, one after the other, and joins them at the seam."""
    from services.executor.learning import demos_from_samples, learn_parts
    from services.graph_store.samples import join_samples

    runner = CellRunner(seed=3)
    recs = []
    for seed in (3, 4):  # the clock continues: demonstration 2 comes after 1 in robot time
        runner.start_demo("stamping", seed)
        recs.append(Recording.from_messages(runner.run_demo()))
    last, first = recs[0].truth[-1], recs[1].truth[0]
    assert last["label"] == first["label"] == "move"
    merged = join_samples([slice_samples(recs[0], last["t_start"], last["t_end"]),
                           slice_samples(recs[1], first["t_start"], first["t_end"])])
    shown = demos_from_samples(merged)
    assert len(shown) == 2, "the merged skill's samples are the two demonstrations' stretches"
    parts = learn_parts("move", merged)
    assert len(parts) == 2
    averaged, _ = learn_skill("move", shown).reference(np.linspace(0, 1, 50))
    assert max(np.linalg.norm(averaged[:, :3] - d.pose[np.linspace(0, len(d.t) - 1, 50).astype(int), :3],
                              axis=1).max() for d in shown) > 0.05, "averaging the parts is far from both"

    limits = Limits()
    runner.reset_objects()
    ex, messages = execute_plans(runner, [(0, "move", plan_skill(0, p, limits)) for p in parts], limits)
    assert ex.state == "done", ex.message
    out = Recording.from_messages(messages)
    spans = [sp for sp in ex.spans if sp.kind != "transition"]
    assert [sp.skill_index for sp in spans] == [0, 0], "one skill, executed as its two parts"
    errors = [_path_error(out, sp.t_start, sp.t_end, d) for sp, d in zip(spans, shown, strict=True)]
    # issue 21's 1 cm: one mixture over a whole 5-6 s part blurred the onset of its quick lift (11.6 and
    # 9.9 mm; BIC stops at 10-11 components whatever the cap), a mixture per 2 s follows it (5.4, 6.8 mm);
    # the averaged skill was 15 cm off both parts
    assert max(errors) < 0.01, f"each part is reproduced as shown: {errors}"
    # the seam: demonstration 2 started where 1 ended (the robot's rest pose), and so does the execution
    at_seam = (out.pose_t >= spans[0].t_end - 0.05) & (out.pose_t <= spans[1].t_start + 0.05)
    jump = np.ptp(out.pose[at_seam, :3], axis=0)
    assert spans[1].t_start - spans[0].t_end < 0.3 and np.linalg.norm(jump) < 0.005, \
        f"joined at the seam in {spans[1].t_start - spans[0].t_end:.2f} s, moving {jump} m"
