"""Falsification's pieces: the search's parameterisation and its differentiable budget margin."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uasnn_jax as u
from uasnn_jax.analysis import feasibility
from uasnn_jax.sim.sampling import draw_parameters, scenario_of_draw
from uasnn_jax.studies import falsify as F
from uasnn_jax.studies.montecarlo import Flight


def _draws(n=6, spec=u.SamplerSpec()):
    return spec, jax.device_get(draw_parameters(jax.random.PRNGKey(11), n, spec))


def test_the_starts_reproduce_their_draws_and_the_box_holds():
    """z of a start maps back to the draw it came from (to the clip of the logit); any z stays in the
    spec's ranges; a parameter its fault type does not use is recorded as the sampler records it."""
    spec, params = _draws()
    starts, z = F.starts_of(params, spec)
    back = jax.device_get(F.draws_of(z, starts, spec))
    for key in ("fault_onset", "fault_severity", "current_amplitude", "current_heading", "initial_error",
                "model_error_added_mass", "second_fault_onset"):
        np.testing.assert_allclose(back[key], params[key], rtol=2e-3, atol=2e-3 * np.ptp(params[key]) + 1e-9)
    for key in ("fault_type", "fault_thruster", "trajectory", "second_fault_type"):
        np.testing.assert_array_equal(back[key], params[key])
    wild = jax.tree_util.tree_map(lambda v: v + 40.0 * jnp.sign(jnp.sin(jnp.arange(v.size).reshape(v.shape) + 1.0)), z)
    out = jax.device_get(F.draws_of(wild, starts, spec))
    for key, (lo, hi) in F.search_box(spec).items():
        if key != "initial_fraction":
            inside = (out[key] >= lo - 1e-12) & (out[key] <= hi + 1e-12)
            used = np.asarray(starts.mask[key]) if key in starts.mask else np.ones(len(inside), bool)
            assert np.all(inside[used]), key
    unused = np.asarray(params["fault_type"]) != 1  # not incipient: the ramp is the sampler's record
    np.testing.assert_array_equal(out["fault_ramp"][unused], params["fault_ramp"][unused])


@pytest.mark.slow  # test_feasibility checks the same vertex enumeration against the LP in the default run
def test_the_differentiable_margin_is_the_lp_margin():
    spec, params = _draws(8)
    sc = jax.vmap(lambda p: scenario_of_draw(p, spec))({k: jnp.asarray(v) for k, v in params.items()})
    lp = feasibility(sc)["budget_margin"]
    n_grid = int(np.ceil(spec.duration / 1.0)) + 1
    jx = np.asarray(jax.jit(jax.vmap(lambda s: F.budget_margin(s, n_grid)))(sc))
    finite = np.isfinite(lp)
    np.testing.assert_allclose(jx[finite], lp[finite], rtol=1e-10, atol=1e-10)
    grad = jax.grad(lambda a: F.budget_margin(_with_amplitude(sc, a), n_grid))(jnp.asarray(0.4))
    assert np.isfinite(float(grad)) and float(grad) < 0  # a stronger current leaves less of the budget


def _with_amplitude(batch, a):
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    return u.replace(one, current=u.replace(one.current, amplitude=a))


@pytest.mark.slow
def test_every_method_charges_its_budget_and_verifies_what_it_reports():
    """On a short horizon with strong currents: each method spends at most its budget, and every
    counterexample it reports is lost after its fault's onset within the budget with its twin kept."""
    pytest.importorskip("cmaes")
    spec = u.SamplerSpec(duration=20.0, onset=(5.0, 15.0), current_amplitude=(0.3, 0.7))
    tsppc = Flight("tsppc", "tsppc", u.paper_gains())
    g = F.gradient_search(tsppc, spec, jax.random.PRNGKey(1), starts=8, refine=4, iterations=2, log=lambda *_: None)
    # the flight of the 8 descended starts, then 2 iterations of 4 gradients
    assert g["cost_ratio"] > 1 and g["history"][0]["cost"] == 8
    assert g["history"][-1]["cost"] == pytest.approx(8 + 8 * g["cost_ratio"])
    ascent = g["history"][1:]
    assert len(ascent) == 2 and all(0 <= h["held_by_budget"] + h["shortened_by_budget"] <= 4 for h in ascent)
    assert all(c["phase"] in ("descent", "ascent") for c in g["counterexamples"])
    # far below every draw's margin the constraint never binds: no step is held, shortened or projected
    free = F.gradient_search(tsppc, spec, jax.random.PRNGKey(1), starts=8, descent=0, refine=4, iterations=2,
                             margin=-10.0, cost_ratio=g["cost_ratio"], log=lambda *_: None)
    assert all(h["held_by_budget"] == h["shortened_by_budget"] == h["along_the_floor"] == 0
               for h in free["history"][1:])
    with pytest.raises(ValueError, match="the ascent needs both or neither"):
        F.gradient_search(tsppc, spec, jax.random.PRNGKey(1), starts=8, refine=0, iterations=2)
    with pytest.raises(ValueError, match=r"refine: must be in \[0, starts = 8\]"):
        F.gradient_search(tsppc, spec, jax.random.PRNGKey(1), starts=8, refine=9, iterations=2)
    c = F.cmaes_search(tsppc, spec, jax.random.PRNGKey(2), budget=64, starts=4, population=8,
                       log=lambda *_: None)
    r = F.random_search(tsppc, spec, jax.random.PRNGKey(3), budget=64, log=lambda *_: None)
    assert c["history"][-1]["cost"] <= 64 and r["history"][-1]["cost"] == 64
    for found in (g, c, r):
        costs = [h["cost"] for h in found["history"]]
        assert costs == sorted(costs)
        best = [h["min_robustness"] for h in found["history"]]
        assert best == sorted(best, reverse=True)  # the smallest so far: never rises
        for record in found["counterexamples"]:
            onset = F.first_onset({k: np.asarray([v]) for k, v in record["draw"].items()})[0]
            assert record["budget_margin"] >= 0 and record["t_end"] >= onset
            assert record["twin_max_ratio"] < 1


@pytest.mark.slow
def test_the_paired_random_search_is_each_flights_own_random_search():
    """Several flights on the same screened draws: each flight's counterexamples (draw, cost, end) are
    those of its own ``random_search`` from the same key, budget and pool, flown alone; the
    per-draw flags mark exactly their costs. Short horizon, strong currents and the margin floor
    lowered, so that there are counterexamples to compare."""
    spec = u.SamplerSpec(duration=20.0, onset=(5.0, 15.0), current_amplitude=(0.3, 0.7))
    flights = [Flight("paper", "tsppc", u.paper_gains()), Flight("soft", "tsppc", u.replace(u.paper_gains(),
                                                                                             K1=u.paper_gains().K1 * 0.5))]
    key, quiet = jax.random.PRNGKey(4), (lambda *_: None)
    both = F.random_search_paired(flights, spec, key, budget=48, margin=-3.0, pool=2, chunk=32, log=quiet)
    total = 0
    for f in flights:
        alone = F.random_search(f, spec, key, budget=48, margin=-3.0, pool=2, chunk=32, log=quiet)
        got = both["runs"][f.label]["counterexamples"]
        assert [(c["cost"], c["t_end"], c["draw"]) for c in got] == \
            [(c["cost"], c["t_end"], c["draw"]) for c in alone["counterexamples"]]
        assert np.flatnonzero(both["falsified"][f.label]).tolist() == [c["cost"] - 1 for c in got]
        total += len(got)
    assert total > 0
    with pytest.raises(ValueError, match="labels must be distinct"):
        F.random_search_paired([flights[0], flights[0]], spec, key, budget=4, log=quiet)


def test_the_frontier_brackets_the_margin_where_counterexamples_stop(monkeypatch):
    """With an oracle search that finds a counterexample exactly when the required margin is at most
    0.13 (at margin 0.13 + (0.13 − m) / 2, halfway back to the edge), the bisection's bracket holds
    0.13, is no wider than the tolerance, and every probe's margin is inside [low, high]."""
    edge = 0.13

    def oracle(flight, spec, seeds, starts, descent, refine, iterations, margin, pool=1, cost_ratio=None, first_seed=0,
               charge=True, log=print):
        found = [{"budget_margin": margin + 0.5 * (edge - margin)}] if margin <= edge else []
        return {"cost_ratio": 2.0, "budget_forward_equivalents": 10.0, "summary": {},
                "runs": {"gradient": [{"counterexamples": found}]}}

    monkeypatch.setattr(F, "run_falsification", oracle)
    r = F.frontier(Flight("tsppc", "tsppc", u.paper_gains()), u.SamplerSpec(), "abrupt", low=-0.4, high=0.5,
                   probes=12, tolerance=0.01, log=lambda *_: None)
    assert r["found"] <= edge < r["none_found_above"] and r["none_found_above"] - r["found"] <= 0.01
    assert all(-0.4 <= p["margin"] <= 0.5 for p in r["probes"])
    nothing = F.frontier(Flight("tsppc", "tsppc", u.paper_gains()), u.SamplerSpec(), "abrupt", low=0.2, high=0.5,
                         log=lambda *_: None)
    assert nothing["found"] is None and nothing["none_found_above"] == 0.2 and len(nothing["probes"]) == 1
    with pytest.raises(ValueError, match="fault_type"):
        F.fault_type_spec(u.SamplerSpec(), "none")


@pytest.mark.slow
def test_a_planted_counterexample_is_found_from_a_distant_start():
    """Planted: abrupt losses of thrusters 1 and 3 at 12 s on a 40 s straight line in a 0.3 m/s current,
    lost after the onset once both severities pass about 0.85 (beyond the thrust budget: the margin
    floor is lowered to −3). From both severities at 0.5 (margin +0.5, R ≈ 0.42), the ascent must reach
    a verified counterexample — lost after the onset at dt and dt/5, its fault-free twin kept — within 8
    iterations, by whichever of its parameters (the severities, the current, the onset, …) it moves; the
    verdict is then replayed from the record alone."""
    spec = u.SamplerSpec(duration=40.0, onset=(10.0, 15.0), fault_types=("abrupt",), second_fault_probability=1.0,
                         current_amplitude=(0.0, 0.7), trajectories=("straight",))
    initial = jax.device_get(draw_parameters(jax.random.PRNGKey(5), 2, spec))
    initial.update(fault_type=np.full(2, 3, np.int32), second_fault_type=np.full(2, 3, np.int32),
                   fault_thruster=np.zeros(2, np.int32), second_fault_thruster=np.full(2, 2, np.int32),
                   fault_severity=np.full(2, 0.5), second_fault_severity=np.full(2, 0.5),
                   fault_onset=np.full(2, 12.0), second_fault_onset=np.full(2, 12.0), current_amplitude=np.full(2, 0.3))
    tsppc = Flight("tsppc", "tsppc", u.paper_gains())
    g = F.ascend(tsppc, spec, initial, iterations=8, margin=-3.0, learning_rate=0.5, cost_ratio=3.0,
                 log=lambda *_: None)
    assert g["counterexamples"], [h["min_robustness"] for h in g["history"]]
    c = g["counterexamples"][0]
    start = np.array([0.5, 0.5, 0.3])
    moved = np.array([c["draw"][k] for k in ("fault_severity", "second_fault_severity", "current_amplitude")])
    assert np.max(np.abs(moved - start)) > 0.05  # the counterexample is the ascent's, not the start
    assert c["t_end"] >= 12.0 and c["t_end_fine"] >= 12.0 and c["twin_max_ratio"] < 1
    replay = scenario_of_draw({k: jnp.asarray(v) for k, v in c["draw"].items()}, spec)
    status = u.simulate(replay, u.paper_gains(), metrics_only=True).status
    assert bool(status.violated) and float(status.t_end) == c["t_end"]


@pytest.mark.slow
def test_the_frontier_folder_reports_plots_and_replays(tmp_path):
    """write_frontier on a frontier record with one counterexample (a real sampler draw, its errors from
    ``counterexample_trace``): the report states the bracket, the figures exist, and the draw in
    counterexamples.json replays through ``load_scenario_file`` to the same scenario."""
    from uasnn_jax.output.falsify import write_frontier
    from uasnn_jax.output.records import load_scenario_file

    spec = u.SamplerSpec(duration=5.0, onset=(1.0, 2.0))
    _, params = _draws(1, spec)
    draw = {k: np.asarray(v)[0].tolist() for k, v in params.items()}
    flight = Flight("tsppc", "tsppc", u.paper_gains())
    trace = F.counterexample_trace(flight, spec, draw)
    assert trace["e"].shape == (50, 6) and trace["rho"].shape == (50, 6)
    ce = {"method": "gradient", "probe_margin": -0.2, "budget_margin": -0.05, "draw": draw}
    record = {"label": "tsppc", "fault_type": "abrupt", "found": -0.05, "none_found_above": 0.0, "seeds": 1,
              "starts": 2, "iterations": 1, "cost_ratio": 2.5, "budget_forward_equivalents": 5.0,
              "probes": [{"margin": -0.2, "largest_margin_found": -0.05,
                          "summary": {"gradient": {"counterexamples": 1}, "random": {"counterexamples": 0}}}],
              "counterexamples": [ce]}
    result = {"spec": spec.to_dict(), "low": -0.2, "high": 0.0, "probes": 2, "tolerance": 0.02, "cost_ratio": 2.5,
              "frontiers": [record], "cross": F.cross_flights([record], [flight], spec),
              "traces": {("tsppc", "abrupt"): trace}}
    write_frontier(result, tmp_path / "fr", {"command": "test"})
    report = (tmp_path / "fr" / "report.md").read_text()
    assert "| tsppc | abrupt | -0.0500 | +0.000 | 1 | 1 / 0 |" in report
    assert (tmp_path / "fr" / "frontier.png").stat().st_size > 0
    assert (tmp_path / "fr" / "counterexample_tsppc_abrupt.png").stat().st_size > 0
    replay_spec, replay_draw, _ = load_scenario_file(tmp_path / "fr" / "counterexamples.json", index=0)
    assert replay_spec == spec
    for k, v in draw.items():
        np.testing.assert_array_equal(np.asarray(replay_draw[k]), np.asarray(v))


def test_the_soft_robustness_is_a_log_mean_exp_with_the_gradient_of_its_definition():
    """On a 3 s rollout with an abrupt fault at 1 s: R̃ from the running metric equals the log-mean-exp
    of the band ratios after the onset computed from the trace (an independent reduction: 1 − q is the
    distance to the nearer bound of (4) in half-widths), lies above R, and its derivative in the fault's
    severity is non-zero and matches central finite differences."""
    from uasnn_jax.control.envelope import band
    from uasnn_jax.sim.metrics import SOFT_MAX_SHARPNESS

    spec = u.SamplerSpec(duration=3.0, onset=(1.0, 1.0 + 1e-9), fault_types=("abrupt",), second_fault_probability=0.0,
                         current_amplitude=(0.5, 0.5 + 1e-9), trajectories=("straight",))
    _, params = _draws(1, spec)
    draw = {k: jnp.asarray(v[0]) for k, v in params.items()}

    def soft(severity):
        sc = scenario_of_draw({**draw, "fault_severity": severity}, spec)
        ro = u.simulate(sc, u.paper_gains())
        onset = jnp.asarray(draw["fault_onset"])
        return F.soft_robustness(jax.tree_util.tree_map(lambda x: x[None], ro.metrics), onset[None], sc.dt[None])[0], ro

    # forward mode, one tangent: one compiled program gives the value, its trace, the derivative and the
    # finite differences
    at = lambda s: jax.jvp(soft, (jnp.asarray(s),), (jnp.asarray(1.0),))
    (value, ro), (g, _) = at(0.7)
    tr = jax.device_get(ro.trace)
    lo, hi = band(scenario_of_draw(draw, spec).envelope, tr.e[0])
    lo, hi, z = np.asarray(lo)[None], np.asarray(hi)[None], np.asarray(tr.e / tr.rho)
    ratio = 1.0 - np.minimum(hi - z, z - lo) / (0.5 * (hi - lo))
    after = (np.asarray(tr.t) >= float(draw["fault_onset"])) & np.asarray(tr.alive, bool)
    b = SOFT_MAX_SHARPNESS
    x = b * ratio[after].ravel()
    expected = 1.0 - (np.log(np.mean(np.exp(x - x.max()))) + x.max()) / b
    # the metric counts the samples after the onset from t_last: equal up to one sample of the count
    assert abs(float(value) - expected) < np.log(1 + 1 / after.sum()) / b + 1e-9
    assert float(value) > 1.0 - ratio[after].max()
    # the hard robustness's metric is the same reduction's maximum (the samples at the steps' starts)
    assert float(ro.metrics.max_band_ratio_after_onset) == pytest.approx(ratio[after].max(), abs=1e-12)
    g = float(g)
    h = 1e-5
    fd = (float(at(0.7 + h)[0][0]) - float(at(0.7 - h)[0][0])) / (2 * h)
    assert g != 0.0 and abs(g - fd) <= 1e-5 * max(1.0, abs(fd)), (g, fd)


@pytest.mark.slow  # compiles the margin program of its own horizon
def test_the_floor_draws_are_the_smallest_lp_margins_of_the_first_eligible_draws():
    """floor_draws(key, 4, spec, m, pool=3) against a recount with the numpy LP: among the first 12
    sampler draws with a fault and an LP margin ≥ m, the 4 of the smallest margin, in draw order."""
    spec, m = u.SamplerSpec(duration=10.0), 0.2
    draws, margins, _, examined = F.floor_draws(jax.random.PRNGKey(4), 4, spec, margin=m, pool=3, chunk=64)
    params = jax.device_get(draw_parameters(jax.random.fold_in(jax.random.PRNGKey(4), 0), 64, spec))
    sc = jax.vmap(lambda p: scenario_of_draw(p, spec))({k: jnp.asarray(v) for k, v in params.items()})
    lp = feasibility(sc)["budget_margin"]
    eligible = np.flatnonzero((lp >= m) & (np.asarray(params["fault_type"]) != 0))[:12]
    assert len(eligible) == 12  # the recount holds the screening's whole pool
    assert examined == eligible[-1] + 1  # the draws a screening charged per margin had to examine
    expected = np.sort(eligible[np.argsort(lp[eligible], kind="stable")[:4]])
    np.testing.assert_allclose(margins, lp[expected], rtol=1e-10, atol=1e-10)
    for k in ("fault_type", "fault_thruster", "fault_onset", "fault_severity", "current_amplitude"):
        np.testing.assert_array_equal(draws[k], np.asarray(params[k])[expected])
    with pytest.raises(ValueError, match="pool: must be ≥ 1"):
        F.floor_draws(jax.random.PRNGKey(4), 4, spec, pool=0)


@pytest.mark.slow  # compiles the margin program of its own horizon
def test_the_projection_keeps_the_longest_step_within_the_margin():
    """From within-margin starts, a step that pushes every severity and current up: the projected
    iterate is z + α·step for the largest α of BACKTRACK whose numpy-LP margin is ≥ m, recounted α by α;
    where none is, the step's tangent part (or nothing), and every iterate's LP margin is ≥ m."""
    spec, m = u.SamplerSpec(duration=10.0), 0.1
    draws, _, _, _ = F.floor_draws(jax.random.PRNGKey(6), 4, spec, margin=m, pool=2, chunk=64)
    starts, z = F.starts_of(draws, spec)
    push = {k: jnp.full_like(v, 3.0 if k in ("fault_severity", "current_amplitude") else 0.0) for k, v in z.items()}
    moved, alpha, beta = F._projection(F._program_spec(spec), F._n_grid(spec))(z, push, starts, jnp.asarray(m))

    def lp_at(a):
        x = jax.tree_util.tree_map(lambda v, d: v + a * d, z, push)
        d = F.draws_of(x, starts, spec)
        return feasibility(jax.vmap(lambda p: scenario_of_draw(p, spec))(d))["budget_margin"]

    within = np.stack([lp_at(a) >= m for a in F.BACKTRACK])  # (A, n)
    expected = np.where(within.any(axis=0), np.asarray(F.BACKTRACK)[np.argmax(within, axis=0)], 0.0)
    np.testing.assert_array_equal(np.asarray(alpha), expected)
    assert np.any(expected < 1.0)  # the push leaves the margin for some start: the projection acted
    # a start the step moved took it alone; a held one took the tangent part, or stayed
    beta = np.asarray(beta)
    assert np.all(beta[expected > 0] == 0) and np.all(np.isin(beta, (0.0,) + F.BACKTRACK))
    step = np.asarray(moved["fault_severity"]) - np.asarray(z["fault_severity"])
    np.testing.assert_allclose(step[expected > 0], 3.0 * expected[expected > 0])
    landed = feasibility(jax.vmap(lambda p: scenario_of_draw(p, spec))(F.draws_of(moved, starts, spec)))
    assert np.all(landed["budget_margin"] >= m - 1e-9), landed["budget_margin"]


def test_the_band_ratio_measures_the_distance_to_the_nearer_bound_of_4():
    """1 − band_ratio is the distance to the nearer bound in half-widths: on δ = 1's band (−1, 1) it is
    1 − |z|; on δ = 0's one-sided bands (0, 1) and (−1, 0) it is 1 at the centre ±½ and 0 at both
    bounds, where ``envelope_ratio`` sees only the bound away from zero."""
    from uasnn_jax.sim.metrics import band_ratio, envelope_ratio

    z = np.array([-0.9, -0.3, 0.0, 0.3, 0.9])
    assert np.allclose(band_ratio(z, -1.0, 1.0), np.abs(z), rtol=0, atol=1e-15)
    up = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    assert np.allclose(band_ratio(up, 0.0, 1.0), [1.0, 0.5, 0.0, 0.5, 1.0], rtol=0, atol=1e-15)
    assert np.allclose(band_ratio(-up, -1.0, 0.0), [1.0, 0.5, 0.0, 0.5, 1.0], rtol=0, atol=1e-15)
    assert float(envelope_ratio(np.array(0.01), np.array(0.0), np.array(1.0))) == pytest.approx(0.01)  # blind to 0


@pytest.mark.slow  # compiles the margin program of its own horizon
def test_the_floor_descent_takes_the_longest_step_down_the_margin_that_stays_within():
    """One step of ``_floor_descent`` from within-margin starts, recounted with the numpy LP: the step is
    s·d with d a unit vector, the LP margin falls along d (a central difference of the LP), s is the
    one of FLOOR_STEPS whose LP margin is the smallest ≥ m, and the landed margin is ≥ m and below the
    start's."""
    spec, m = u.SamplerSpec(duration=10.0), 0.1
    draws, start_margins, _, _ = F.floor_draws(jax.random.PRNGKey(7), 6, spec, margin=m, chunk=64)
    starts, z = F.starts_of(draws, spec)
    moved, s, landed = F._floor_descent(F._program_spec(spec), F._n_grid(spec))(z, starts, jnp.asarray(m))
    s = np.asarray(s)
    assert np.all(s > 0)  # every start is well above the floor: some step fits

    def lp_at(x):
        return feasibility(jax.vmap(lambda p: scenario_of_draw(p, spec))(F.draws_of(x, starts, spec)))["budget_margin"]

    d = jax.tree_util.tree_map(lambda a, b: (np.asarray(a) - np.asarray(b)) / s.reshape((-1,) + (1,) * (a.ndim - 1)),
                               moved, z)
    norm = np.sqrt(sum(np.sum(np.reshape(v, (len(s), -1)) ** 2, axis=1) for v in d.values()))
    np.testing.assert_allclose(norm, 1.0, rtol=1e-9)
    at = lambda h: lp_at(jax.tree_util.tree_map(lambda a, b: a + h * b, z, d))
    assert np.all(at(1e-4) - at(-1e-4) < 0)  # the LP margin falls along d
    lp = lp_at(moved)
    for length in F.FLOOR_STEPS:  # no other length lands lower within the margin
        other = at(length)
        assert np.all((other < m) | (other >= lp - 1e-9)), (length, other, lp)
    np.testing.assert_allclose(np.asarray(landed), lp, rtol=1e-9, atol=1e-9)
    assert np.all(lp >= m - 1e-9) and np.all(lp < start_margins)


def test_the_summary_charges_the_margin_work_at_its_measured_rate():
    """``summarise`` on two hand-made seeds: per method the counterexamples, the forward equivalents per
    counterexample (budget × seeds / found) and, charged, (that + examined × margin ratio + descent
    seconds / rollout seconds) / found."""
    draw = {"fault_type": 1, "fault_thruster": 0, "fault_onset": 30.0}
    runs = {"gradient": [{"examined": 100, "descent_seconds": 2.0, "counterexamples": [{"cost": 5.0, "draw": draw}]},
                         {"examined": 300, "descent_seconds": 4.0, "counterexamples": []}],
            "random": [{"examined": 1000, "counterexamples": []}, {"examined": 1000, "counterexamples": []}]}
    s = F.summarise(runs, budget=50.0, margin_ratio=0.1, rollout_seconds=0.02)
    g = s["gradient"]
    assert (g["counterexamples"], g["falsified"], g["per_counterexample"]) == (1, 1, 100.0)
    assert g["margin_forward_equivalents"] == pytest.approx(400 * 0.1 + 6.0 / 0.02)
    assert g["per_counterexample_charged"] == pytest.approx(100.0 + 40.0 + 300.0)
    assert s["random"]["per_counterexample"] is None and s["random"]["margin_forward_equivalents"] == pytest.approx(200.0)


def test_the_minimax_rounds_take_the_counterexamples_first_then_the_lowest_robustness():
    """``tuning.minimax.hardest`` on a hand-made search record: its verified counterexamples in the order
    found, then the ascent's final draws by increasing R, as many as asked."""
    from tuning.minimax import hardest

    final = {"fault_severity": [0.1, 0.2, 0.3, 0.4], "fault_onset": [21.0, 22.0, 23.0, 24.0]}
    search = {"final_draws": final, "final_robustness": [0.30, 0.05, 0.60, 0.10],
              "counterexamples": [{"draw": {"fault_severity": 0.9, "fault_onset": 50.0}}]}
    rows = hardest(search, 3)
    np.testing.assert_array_equal(rows["fault_severity"], [0.9, 0.2, 0.4])
    np.testing.assert_array_equal(rows["fault_onset"], [50.0, 22.0, 24.0])


@pytest.mark.slow  # compiles the gradient method's programs of its own horizon
def test_the_gradient_adversary_round_returns_within_margin_draws():
    """One round of min–max's gradient adversary (``gradient_search`` against the gains of the moment):
    ``hard`` draws, each with a numpy-LP margin ≥ m, a measured gradient cost ratio, and as many losses
    recorded as the search verified."""
    from tuning.minimax import MinimaxConfig, _adversary_round

    spec, m = u.SamplerSpec(duration=10.0, onset=(2.0, 8.0), current_amplitude=(0.3, 0.7)), 0.05
    mm = MinimaxConfig(starts=8, descent=1, refine=4, iterations=1, hard=4, adversarial=4, pool=2, margin=m)
    hard, record, ratio = _adversary_round(Flight("paper", "tsppc", u.paper_gains()), spec, jax.random.PRNGKey(2),
                                           mm, None)
    assert all(len(v) == mm.hard for v in hard.values())
    sc = jax.vmap(lambda p: scenario_of_draw(p, spec))({k: jnp.asarray(v) for k, v in hard.items()})
    assert np.all(feasibility(sc)["budget_margin"] >= m - 1e-9)
    assert ratio > 0 and record["adversary_lost_after_onset"] >= 0
    assert record["adversary_min_robustness"] <= 1.0


def test_the_minimax_judge_counts_and_pairs_the_verified_counterexamples(monkeypatch):
    """``tuning.minimax.adversary_rates`` over two seeds of a stand-in paired search (four draws each; a
    draw's verified counterexample per flight written out by hand): the counts, seeds falsified and
    per-draw rates per flight, and the McNemar table of the pair, recounted from the same table."""
    import uasnn_jax.studies as studies
    from tuning.minimax import adversary_rates

    lost = {0: {"a": [1, 0, 0, 1], "b": [1, 0, 0, 0]}, 1: {"a": [0, 0, 0, 0], "b": [0, 1, 0, 0]}}
    calls = []

    def paired_search(flights, spec, key, budget, margin, pool, log):
        seed = len(calls)
        calls.append(budget)
        runs, falsified = {}, {}
        for f in flights:
            hit = np.asarray(lost[seed][f.label], bool)
            records = [{"cost": float(i + 1), "draw": {"fault_type": 1, "fault_thruster": i, "fault_onset": 30.0}}
                       for i in np.flatnonzero(hit)]
            runs[f.label] = {"counterexamples": records, "screening_seconds": 0.5}
            falsified[f.label] = hit
        return {"runs": runs, "falsified": falsified}

    monkeypatch.setattr(studies, "random_search_paired", paired_search)
    flights = [Flight("a", "tsppc", u.paper_gains()), Flight("b", "tsppc", u.paper_gains())]
    r = adversary_rates(flights, u.SamplerSpec(), 0.0, 16, seeds=2, budget=4, log=lambda *_: None)
    assert calls == [4, 4]
    a, b = r["summary"]["a"], r["summary"]["b"]
    assert (a["counterexamples"], a["falsified"], b["counterexamples"], b["falsified"]) == (2, 1, 2, 2)
    assert a["per_counterexample"] == pytest.approx(8 / 2)
    assert a["per_draw"]["rate"] == pytest.approx(2 / 8)
    p = r["pairs"]["a vs b"]  # "kept": not a counterexample
    assert (p["both"], p["only_first"], p["only_second"], p["neither"]) == (5, 1, 1, 1)
