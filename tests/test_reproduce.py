"""The published result blocks come from `python -m experiments.reproduce`, and the
headline claims hold from perturbed starts (slow: the full 5 s runs, some minutes here). The
blocks rendered from committed benchmark files (`reproduce.FILE_SECTIONS`) are also checked
without running anything (fast)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from experiments import published, reproduce


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """The reproduce command, run once, in a fresh process (as a user runs it; it compiles some
    hundred large programs, which this test process need not hold)."""
    out = tmp_path_factory.mktemp("reproduce")
    root = published.ROOT
    subprocess.run([sys.executable, "-m", "experiments.reproduce", "--out", str(out)], cwd=root, check=True)
    blocks = {n: (out / f"{n}.md").read_text()[:-1] for n in reproduce.SECTIONS}
    with open(out / "results.json") as f:
        return out, blocks, json.load(f)


@pytest.mark.slow
def test_published_blocks_agree_with_the_reproduce_command(reproduced):
    """Every block in README.md and docs/ agrees with a fresh run of the reproduce command under
    its section's policy (`experiments/published.py`): exact to the printed digit for the
    contracting loops, verdicts and ensemble spreads for the chaotic ones."""
    _, blocks, _ = reproduced
    homes = published.find_blocks()
    assert set(homes) == set(reproduce.SECTIONS)
    policy = reproduce.POLICIES.get
    bad = {n: published.disagreements(homes[n][1], blocks[n], policy(n, published.Policy())) for n in homes}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"stale blocks (run python -m experiments.reproduce --update-readme): {bad}"


@pytest.mark.parametrize("name", reproduce.FILE_SECTIONS)
def test_benchmark_blocks_equal_the_committed_results(name, tmp_path):
    """The Performance block renders `benchmarks/results.json` and the sweep-throughput block
    `benchmarks/sweep_full.json` (machine-dependent timings, not re-measured): the published
    block shows what the committed files hold, exactly."""
    homes = published.find_blocks()
    assert name in homes, f"no README.md or docs/ page has the block {name!r}"
    assert homes[name][1] == reproduce.RUNNERS[name](str(tmp_path), {}), (
        f"block {name!r} is stale: run python -m experiments.reproduce --only {name} --update-readme"
    )


def test_every_section_is_published_once():
    assert set(published.find_blocks()) == set(reproduce.SECTIONS)
    assert set(reproduce.POLICIES) <= set(reproduce.SECTIONS)


def test_a_block_published_twice_is_an_error(tmp_path):
    (tmp_path / "docs").mkdir()
    block = "<!-- reproduce:paper -->\nx\n<!-- /reproduce:paper -->\n"
    (tmp_path / "README.md").write_text(block)
    (tmp_path / "docs" / "a.md").write_text(block)
    with pytest.raises(ValueError, match="published twice"):
        published.find_blocks(str(tmp_path))


def test_write_blocks_replaces_each_block_in_its_own_file(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("top\n<!-- reproduce:a -->\nold a\n<!-- /reproduce:a -->\nend\n")
    (tmp_path / "docs" / "p.md").write_text("<!-- reproduce:b -->\n<!-- /reproduce:b -->\n")
    published.write_blocks({"a": "new a", "b": "new\nb"}, str(tmp_path))
    readme = (tmp_path / "README.md").read_text()
    assert readme == "top\n<!-- reproduce:a -->\nnew a\n<!-- /reproduce:a -->\nend\n"
    assert published.find_blocks(str(tmp_path))["b"][1] == "new\nb"


TABLE = """| Metric | pid | fbl_fast |
|---|---|---|
| J | 0.7989 [0.7982, 0.8199] | 0.1735 [0.1627, 0.1896] |
| Ensemble | 0/8: not met | 8/8: met |
Poles -62.7 ± 0.67j."""
POLICY = published.Policy(chaotic=("fbl_fast",), free=("re:^Poles",))


def test_exact_parts_pass_a_last_digit_flip_and_fail_a_changed_digit():
    assert published.disagreements(TABLE, TABLE, POLICY) == []
    flip = TABLE.replace("0.7989 [", "0.7990 [")  # one unit of the last printed digit
    assert published.disagreements(TABLE, flip, POLICY) == []
    changed = TABLE.replace("0.7989 [", "0.7999 [")
    assert len(published.disagreements(TABLE, changed, POLICY)) == 1
    assert published.disagreements(TABLE, TABLE.replace("0/8: not met", "1/8: fragile"), POLICY)


def test_chaotic_parts_compare_verdicts_and_spreads():
    inside = TABLE.replace("0.1735 [0.1627, 0.1896]", "0.1801 [0.1655, 0.1912]")
    assert published.disagreements(TABLE, inside, POLICY) == []
    outside = TABLE.replace("0.1735 [0.1627, 0.1896]", "0.2601 [0.2500, 0.2700]")
    assert len(published.disagreements(TABLE, outside, POLICY)) == 1
    # a count is another draw within its binomial spread, and the verdict is the count's
    assert published.disagreements(TABLE, TABLE.replace("8/8: met", "7/8: fragile"), POLICY) == []
    assert len(published.disagreements(TABLE, TABLE.replace("8/8: met", "2/8: fragile"), POLICY)) == 1
    assert len(published.disagreements(TABLE, TABLE.replace("8/8: met", "8/8: yes"), POLICY)) == 1
    # a free line is not compared at all; the same line compared exactly fails
    poles = TABLE.replace("-62.7 ± 0.67j", "-65 (x2)")
    assert published.disagreements(TABLE, poles, POLICY) == []
    assert published.disagreements(TABLE, poles, published.Policy(chaotic=("fbl_fast",)))


def test_a_pair_of_counts_of_one_total_reads_as_two_counts():
    """A by-speed cell "meets / beats of n" (the sweep block) holds two counts of n, each
    compared within its binomial spread (not one count "meets of beats")."""
    table = "| V | nnfbl_2dof |\n|---|---|\n| 5 | 8 / 6 of 8 |"
    policy = published.Policy(chaotic=("nnfbl_2dof",))
    assert published.disagreements(table, table.replace("8 / 6", "7 / 6"), policy) == []
    assert len(published.disagreements(table, table.replace("8 / 6", "8 / 0"), policy)) == 1


def test_a_changed_line_count_is_a_disagreement():
    assert published.disagreements(TABLE, TABLE + "\nmore") == ["5 lines published, 6 rendered"]


def _meets(m: dict) -> None:
    after, before = m["after"], m["before"]
    s = after["tuning"]
    assert s["all_ok"] and s["all_meet_requirements"]
    assert s["rise_time_s_worst"] <= 0.1 and s["overshoot_pct_worst"] <= 5.0
    assert s["J_worst"] < before["tuning"]["J_worst"]
    # the validation runs (the nominal twice, + 32 perturbed by 1e-9): at least 90 % meet the
    # requirements (measured: 32-34 of 34 from these starts; the post-bump overshoot has a tail of a
    # few per cent of draws above 5 % that no pole set here removes, docs/reproducing.md#ensembles)
    v = after["validation"]
    assert v["n"] == 34 and v["n_meet"] >= 0.9 * v["n"], v


@pytest.mark.slow
def test_tuner_meets_the_requirements_from_three_starts_1e9_apart(reproduced):
    """`avss tune configs/tune_fbl.toml` from the paper's poles (39) and from two starts moved by
    1e-9 relative (another machine's rounding; the reproduce command's `starts` section): each
    ends meeting the requirements on the exact plant, with J below the start's, and in at least
    90 % of its validation runs."""
    _, _, results = reproduced
    for key in ("tune_nominal", "tune_start0", "tune_start1"):
        _meets(results[key])


@pytest.mark.slow
def test_paper_run_tuned_fbl_meets_in_most_ensemble_members(reproduced):
    """`fbl_tuned` is chaotic (the `tail` block): its 8-member count is a draw of the rounding
    (8/8 and 6/8 measured on the same poles from two builds of the loop whose arithmetic differs
    only in rounding; its tail of 64 bounds the rate), so the claim is its nominal run and most
    members, with J below every PID member's. The contracting `fbl_2dof` carries "met"."""
    _, _, results = reproduced
    m = results["paper"]
    tuned = m["fbl_tuned"]
    assert tuned["meets_requirements"] and tuned["ensemble"]["n"] == 8
    assert tuned["ensemble"]["n_meet"] >= 5 and tuned["ensemble"]["verdict"] in ("met", "fragile"), tuned[
        "ensemble"
    ]
    assert tuned["J"] < m["pid"]["J"] and tuned["ensemble"]["J"]["max"] < m["pid"]["ensemble"]["J"]["min"]
    for name, mm in m.items():  # every column reports its spread
        assert mm["ensemble"]["n"] == 8 and mm["ensemble"]["verdict"] in ("met", "fragile", "not met")


@pytest.mark.slow
def test_tail_of_64_members(reproduced):
    _, _, results = reproduced
    tail = results["tail"]
    assert all(t["n"] == 64 for t in tail.values())
    # the chaotic FBLs' tails are a draw of the tuner's path (measured 58-64 of 64 for fbl_tuned);
    # the contracting fbl_2dof meets in every member, and at least as often as either
    assert tail["fbl_2dof"]["n_meet"] == 64
    assert tail["fbl_2dof"]["n_meet"] >= max(tail["fbl_tuned"]["n_meet"], tail["fbl_fast"]["n_meet"])


@pytest.mark.slow
def test_two_dof_fbl_meets_in_all_64_and_contracts(reproduced):
    """The settling controller: 64 of 64 perturbed members meet the requirements, its paper-run
    ensemble says "met" with J below every PID member's, and a 1e-14 change of `plant.ms` moves
    its travel by at most 1e-9 m (the travel-only FBLs: millimetres)."""
    _, _, results = reproduced
    assert results["tail"]["fbl_2dof"]["n"] == 64 and results["tail"]["fbl_2dof"]["n_meet"] == 64
    m = results["paper"]
    assert m["fbl_2dof"]["ensemble"]["verdict"] == "met"
    assert m["fbl_2dof"]["ensemble"]["J"]["max"] < m["pid"]["ensemble"]["J"]["min"]
    assert results["chaos_dy_m"]["fbl_2dof"] <= 1e-9 < 1e-4 < results["chaos_dy_m"]["fbl_tuned"]


@pytest.mark.slow
def test_two_dof_tuner_descends_to_a_feasible_selection(reproduced):
    """`avss tune configs/tune_fbl_2dof.toml` (the contracting loop): the mean loss of the last 5
    iterations is at most 0.7x the first; the equal-budget random searches are reported beside
    it. Whether an iterate also meets the requirements on every validation run sits at the
    rounding of the limits (3 of 41 iterates in one build of the loop, 0 in another whose first
    iterations' losses are equal to the last bit), so it is reported, not asserted."""
    _, _, results = reproduced
    r = results["tunerandom"]
    assert r["tuner"]["ratio"] <= 0.7 and isinstance(r["tuner"]["feasible"], bool)
    assert len(r["random"]) == 5 and all(s["n_feasible"] <= r["budget"] for s in r["random"])


@pytest.mark.slow
def test_nn_controller_meets_settles_and_contracts(reproduced):
    """`nnfbl_2dof` (NN-FBL with the network `G~` trained in the loop): "met" in the paper run's
    ensemble with J below every PID member's, within 1 mm of r from 2.5 s to the 3.5 s step in
    every member, and a 1e-14 change of `plant.ms` moves its travel by at most 1e-9 m."""
    _, _, results = reproduced
    m = results["paper"]
    e = m["nnfbl_2dof"]["ensemble"]
    assert e["verdict"] == "met" and e["J"]["max"] < m["pid"]["ensemble"]["J"]["min"]
    assert m["nnfbl_2dof"]["settle_dev"] <= 1e-3 and e["settle_dev"]["max"] <= 1e-3
    assert results["nncontrol"]["chaos_dy_m"]["nnfbl_2dof"] <= 1e-9


@pytest.mark.slow
def test_network_training_descends_to_a_settling_selection(reproduced):
    """`avss tune configs/tune_nnfbl_2dof.toml`: the loss's last-5 mean is at most 0.7x its first,
    and the selection meets the targets and settles within 1 mm on every validation run."""
    _, _, results = reproduced
    r = results["nntune"]["tune_nn"]
    assert r["loss_last5"] <= 0.7 * r["loss_first"]
    assert r["feasible_iterations"] and r["selection"]["iteration"] in r["feasible_iterations"]
    v = r["validation"]
    assert v["feasible"] and v["n_meet"] == v["n"] == 34 and v["settle_max"] <= 1e-3


@pytest.mark.slow
def test_bound_is_below_every_controller_and_on_its_plateau(reproduced):
    """`avss bound` (the `bound` block): on the paper scenario (J) and on each ISO 8608 road
    (a_w, classes A-D; D without the contact constraint), the bound is below every controller of
    this actuator that runs to the end and keeps the travel limit; on classes B-D its exact value
    decreased by less than 1 % over its last 10 iterations (measured 0.0004-0.9 %). On class A the
    descent is still going at 150 iterations (1-2 % per 10; 300 iterations on A at 10 m/s: 0.116
    -> 0.081 m/s^2 from iteration 100), so there the published value is above the true bound: it is
    asserted below the controllers only."""
    _, _, results = reproduced
    b = results["bound"]
    assert len(b["comfort"]) == 12
    for key, r in [("paper_J", b["paper_J"]), *b["comfort"].items()]:
        assert r["below_every_controller"] and r["bound"]["status"] == "ok", (key, r["bound"])
        assert r["last10_rel_change"] is not None and r["last10_rel_change"] >= 0
        if key[0] in "BCD":
            assert r["last10_rel_change"] < 0.01, (key, r["last10_rel_change"])
    assert b["paper_J"]["bound"]["J"] < b["paper_J"]["controllers"]["pid"]["J"]
    # the comfort law rides below passive with no more tyre load on every class A and B road
    for key, r in b["comfort"].items():
        if key[0] in "AB":
            law = r["controllers"][reproduce.COMFORT_LAW]
            assert law["status"] == "ok", key
            assert law["ratio_to_passive"]["body_acc_wk_rms"] < 1, key
            assert law["ratio_to_passive"]["tyre_load_rms_ratio"] <= 1.1, key
    # on class D no input rides better than the passive car
    assert all(
        r["bound"]["ratio_to_passive"]["body_acc_wk_rms"] > 1 for k, r in b["comfort"].items() if k[0] == "D"
    )


@pytest.mark.slow
def test_accuracy_block_bounds_the_documented_error(reproduced):
    _, _, results = reproduced
    acc = results["accuracy"]
    assert set(acc) == {"pid.n_sub1", "pid.n_sub2", "fbl_fast.n_sub1", "fbl_fast.n_sub2"}
    assert all(0 < v < 5e-5 for v in acc.values())
    assert acc["pid.n_sub2"] < acc["pid.n_sub1"] and acc["fbl_fast.n_sub2"] < acc["fbl_fast.n_sub1"]
    # the open loop (passive plant through the bump): inside the 1e-6 m requirement at one step
    ol = results["accuracy_open_loop"]
    assert 0 < ol["n_sub2"] < ol["n_sub1"] < 1e-6


@pytest.mark.slow
def test_npc_meets_in_every_member(reproduced):
    """NN predictive control meets the requirements in the paper run's 8 members and in
    32 more (seed 0), with J below the Table 2 PID's."""
    _, _, results = reproduced
    npc, pid = results["paper"]["npc"], results["paper"]["pid"]
    assert npc["ensemble"]["verdict"] == "met" and npc["J"] < pid["J"]
    e32 = results["nncontrol"]["npc_ensemble32"]
    assert e32["n"] == 32 and e32["n_meet"] == 32


@pytest.mark.slow
def test_comfort_law_beats_passive_on_class_b_and_contracts(reproduced):
    """The `comfortlaw` block: `avss tune configs/tune_preview.toml` ends feasible and no worse
    than its start (the fit to the bound) on the validation roads, every one of them below the
    passive car's a_w; the shipped law on 5 s of class B at 20 m/s rides below passive with at
    most 1.1x its RMS tyre load, status ok; on every class a 1e-14 change of the sprung mass moves
    its travel by at most 1e-9 m."""
    _, _, results = reproduced
    r = results["comfortlaw"]
    before, after = r["tune"]["before"], r["tune"]["after"]
    assert after["feasible"] and after["score"] <= before["score"] and after["aw_ratio_max"] < 1
    b = r["roads"]["B"]
    assert b["status"] == "ok" and b["body_acc_wk_rms"] < 1 and b["tyre_load_rms_ratio"] <= 1.1
    assert all(v["dy_1e-14_m"] <= 1e-9 for v in r["roads"].values())


@pytest.mark.slow
def test_unilateral_tyre_block(reproduced):
    """The `tyre` block: on the paper run with the unilateral tyre every FBL that runs to the end
    with the linear one hits the travel limit after the bump; the PID still runs, and every
    controller that lifts the wheel and runs to the end with both tyres keeps it off the road
    longer."""
    _, _, results = reproduced
    lin, uni = results["tyre"]["linear"], results["tyre"]["unilateral"]
    assert set(lin) == set(uni)
    assert uni["pid"]["status"] == lin["pid"]["status"] == "ok"
    lifted = [
        n for n in lin if lin[n]["time_off_ground_s"] > 0 and lin[n]["status"] == uni[n]["status"] == "ok"
    ]
    assert lifted and all(uni[n]["time_off_ground_s"] >= lin[n]["time_off_ground_s"] for n in lifted)
