"""Issue 27: gait events, contacts and spatio-temporal parameters on the shared trials, against
the events and the parameters Vicon stored in them."""

from __future__ import annotations

import copy
import json
import warnings

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import C3D_DIR, require_corpus

from mocap_fit.fit.events import (
    compare_events,
    event_markers,
    progression,
    trial_events,
    unmatched_detected,
)
from mocap_fit.fit.gait import cycles, normalise_cycles, spatiotemporal
from mocap_fit.io import load_trial
from mocap_fit.model.config import load_config

BTK = "btk/PiG_Motion-FlatFoot-Full.c3d"
PYCGM = "pycgm/Movement_trial.c3d"
JUMP2 = "c3d-org/sample00/Sample_Jump2.c3d"
CONFIG = {BTK: "pig_fullbody", PYCGM: "pig_fullbody", JUMP2: "helen_hayes"}


def _events(trial, name, warns=None):
    return trial_events(trial, config=load_config(CONFIG[name]), warns=warns)


def _print_table(rows):
    print(f"{'file_s':>8} {'ours_s':>8} {'diff':>5}  side    event")
    for r in rows:
        ours = "-" if r["time_ours_s"] is None else f"{r['time_ours_s']:.3f}"
        print(f"{r['time_file_s']:8.3f} {ours:>8} {str(r['difference_frames']):>5}  "
              f"{r['side']:<7} {r['event']}")


def test_file_events_are_read_in_trial_time():
    """EVENT:TIMES are (minutes, seconds) of the capture, whose frame 1 is at 0 s: the btk walk
    starts at frame 148, so its first event (1.53 s) is at 0.06 s of the trial; Sample_Jump2's
    events name their kind in CONTEXTS, with empty LABELS."""
    require_corpus()
    tr = load_trial(C3D_DIR / BTK)
    assert tr.first_frame == 148 and len(tr.events) == 12
    first = tr.events[0]
    assert (first.side, first.kind, first.source) == ("right", "Foot Strike", "file")
    assert first.time == pytest.approx(1.53 - 1.47, abs=1e-6)
    kinds = {(e.side, e.kind) for e in tr.events}
    assert kinds == {(s, k) for s in ("left", "right") for k in ("Foot Strike", "Foot Off")}
    jump = load_trial(C3D_DIR / JUMP2)
    assert [(e.kind, e.frame(jump.rate)) for e in jump.events] == [
        ("Start", 2), ("Take-Off", 83), ("Landing", 142), ("End", 214)]


@pytest.mark.parametrize("name", [BTK, PYCGM])
def test_walk_events_match_the_files_within_two_frames(name):
    """Every foot event the file stores is matched by one of ours of the same side and kind
    within 2 frames, and none of ours lacks a file event inside the stretch the file annotates
    (btk: 12 events, at most 2 frames apart; pycgm stores none)."""
    require_corpus()
    tr = load_trial(C3D_DIR / name)
    ours = _events(tr, name)
    rows = compare_events(tr.events, ours, tr.rate)
    _print_table(rows)
    assert len(rows) == len(tr.events)
    assert all(r["difference_frames"] is not None and abs(r["difference_frames"]) <= 2
               for r in rows), rows
    assert not unmatched_detected(tr.events, ours, tr.rate)
    if name == BTK:
        assert len(rows) == 12
        # the plates time the strikes and offs they measure
        assert {(e.side, e.kind) for e in ours if e.source == "plates"} == {
            ("right", "Foot Strike"), ("right", "Foot Off"), ("left", "Foot Strike"),
            ("left", "Foot Off")}


def test_pycgm_plates_time_its_stair_steps():
    """pycgm's walk goes down a staircase of four plates (their surfaces at 0, 0.19, 0.39 and
    0.58 m): each foot strike and foot off a plate measures comes from the plates, at the
    analog rate, and no flight is found."""
    require_corpus()
    tr = load_trial(C3D_DIR / PYCGM)
    ours = _events(tr, PYCGM)
    plates = [(e.frame(tr.rate), e.side, e.kind) for e in ours if e.source == "plates"]
    assert plates == [(41, "right", "Foot Strike"), (105, "left", "Foot Strike"),
                      (125, "right", "Foot Off"), (166, "right", "Foot Strike"),
                      (187, "left", "Foot Off"), (230, "left", "Foot Strike"),
                      (251, "right", "Foot Off")]
    assert not [e for e in ours if e.kind in ("Take-Off", "Landing")]


def test_sample_jump2_take_off_and_landing_within_one_frame():
    require_corpus()
    tr = load_trial(C3D_DIR / JUMP2)
    ours = _events(tr, JUMP2)
    rows = compare_events(tr.events, ours, tr.rate)
    _print_table(rows)
    assert [r["event"] for r in rows] == ["Take-Off", "Landing"]
    assert all(abs(r["difference_frames"]) <= 1 for r in rows), rows
    # the flight phase runs between them
    from mocap_fit.fit.reference import make_phases

    gm = event_markers(tr, config=load_config("helen_hayes"))
    phases = make_phases(tr, None, "auto", [gm.feet["left"], gm.feet["right"]])[0]
    fl = [p for p in phases if p.kind == "flight"]
    take_off = next(e for e in ours if e.kind == "Take-Off")
    landing = next(e for e in ours if e.kind == "Landing")
    assert len(fl) == 1
    assert fl[0].start == take_off.frame(tr.rate) and fl[0].stop == landing.frame(tr.rate)


def _edited(tr, how):
    t = copy.deepcopy(tr)
    if how == "feet raised 40 mm":
        idx = t.index()
        for m in ("LHEE", "LTOE", "RHEE", "RTOE"):
            t.markers[:, idx[m], 2] += 0.040
    elif how == "floor lowered 25 mm":
        t.markers[..., 2] -= 0.025
        for p in t.force_plates:
            for a in (p.corners, p.cop, p.cop_pt):
                a[..., 2] -= 0.025
    elif how == "no plates":
        t.force_plates = []
    return t


@pytest.mark.parametrize("how", ["feet raised 40 mm", "floor lowered 25 mm", "no plates"])
@pytest.mark.parametrize("name", [BTK, PYCGM])
def test_walks_survive_shoes_floors_and_missing_plates(name, how):
    """With every foot marker raised by 40 mm (shoes, marker bases), the floor 25 mm below z = 0,
    or the plates removed, the walks still get no flight phase and the file's events within 2
    frames (from the markers where there are no plates)."""
    from mocap_fit.fit.events import contacts_and_events, event_markers

    require_corpus()
    tr = _edited(load_trial(C3D_DIR / name), how)
    gm = event_markers(tr, config=load_config(CONFIG[name]))
    sides = ["left", "right"]
    phases, _, _, ours, _ = contacts_and_events(tr, gm, [gm.feet[s] for s in sides], sides)
    assert [p.kind for p in phases] == ["contact"]
    rows = compare_events(tr.events, ours, tr.rate)
    assert all(r["difference_frames"] is not None and abs(r["difference_frames"]) <= 2
               for r in rows), rows
    if how == "no plates":
        assert {e.source for e in ours} <= {"markers"}


def _vicon_analysis(tr_path):
    from pathlib import Path

    from mocap_fit.io.c3d_raw import read_raw

    an = read_raw(Path(tr_path)).params["ANALYSIS"]
    return {(c.strip().lower(), n.strip()): float(v) for n, c, v in
            zip(an["NAMES"], an["CONTEXTS"], np.asarray(an["VALUES"]).ravel(), strict=True)}


VICON_NAMES = {"Cadence": "cadence_steps_min", "Walking Speed": "walking_speed_m_s",
               "Stride Time": "stride_time_s", "Step Time": "step_time_s",
               "Opposite Foot Off": "opposite_foot_off_pct",
               "Opposite Foot Contact": "opposite_foot_contact_pct", "Foot Off": "foot_off_pct",
               "Single Support": "single_support_s", "Double Support": "double_support_s",
               "Stride Length": "stride_length_m", "Step Length": "step_length_m"}


def test_spatiotemporal_definitions_reproduce_vicons():
    """From the file's own events and markers, our definitions give the parameters Vicon stored
    in the btk walk's ANALYSIS group, for its first complete cycle of each side, to its float32
    rounding; from our detected events, the means over every complete cycle stay within what
    two frames (0.02 s) move them."""
    require_corpus()
    tr = load_trial(C3D_DIR / BTK)
    vic = _vicon_analysis(C3D_DIR / BTK)
    gm = event_markers(tr, config=load_config("pig_fullbody"))
    from_file = spatiotemporal(tr.events, gm.heel, gm.toe, tr.rate)
    ours = spatiotemporal(_events(tr, BTK), gm.heel, gm.toe, tr.rate)
    print(f"{'parameter':22s} {'side':5s} {'Vicon':>8} {'file ev.':>8} {'ours':>8}")
    for side in ("left", "right"):
        first = from_file[side]["cycles"][0]
        for vname, key in VICON_NAMES.items():
            print(f"{vname:22s} {side:5s} {vic[side, vname]:8.3f} {first[key]:8.3f} "
                  f"{ours[side][key]:8.3f}")
            assert first[key] == pytest.approx(vic[side, vname], rel=2e-4, abs=2e-4), vname
        assert ours[side]["n_cycles"] >= 2
        mean_file = from_file[side]
        assert abs(ours[side]["stride_time_s"] - mean_file["stride_time_s"]) < 0.02
        assert abs(ours[side]["cadence_steps_min"] - mean_file["cadence_steps_min"]) < 3.0
        assert abs(ours[side]["stance_pct"] - mean_file["stance_pct"]) < 2.5
        assert abs(ours[side]["stride_length_m"] - mean_file["stride_length_m"]) < 0.03
        assert abs(ours[side]["step_length_m"] - mean_file["step_length_m"]) < 0.03
        assert 0.03 < ours[side]["step_width_m"] < 0.25


def test_cycles_need_the_opposite_foot():
    """A cycle is complete only with the opposite foot off, the opposite strike and its own foot
    off inside it, in that order (Vicon's first right cycle of the btk walk lacks the left foot
    off)."""
    require_corpus()
    tr = load_trial(C3D_DIR / BTK)
    right = cycles(tr.events, "right")
    assert [(round(c["start"], 2), round(c["end"], 2)) for c in right] == [(1.07, 2.10),
                                                                         (2.10, 3.12)]


def test_normalised_cycles_resample_linearly():
    rate = 100.0
    t = np.arange(300) / rate
    x = np.stack([t, 2 * t], axis=1)
    out = normalise_cycles(x, rate, [(0.5, 1.5)])
    assert out.shape == (1, 101, 2)
    assert np.allclose(out[0, :, 0], np.linspace(0.5, 1.5, 101))
    x[120, 0] = np.nan  # a gap inside the cycle: no curve for that column
    out = normalise_cycles(x, rate, [(0.5, 1.5)])
    assert np.isnan(out[0, :, 0]).all() and np.isfinite(out[0, :, 1]).all()


@pytest.fixture(scope="module")
def btk_fit(tmp_path_factory):
    from mocap_fit.pipeline import fit_trial

    require_corpus()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit_trial(C3D_DIR / BTK, static=C3D_DIR / "btk/PiG_Calibration-FlatFoot-Full.c3d",
                        sex="male")
    out = res.save(tmp_path_factory.mktemp("btk") / "out", rrd=False)
    return res, out


def test_fit_writes_events_gait_and_cycles(btk_fit):
    """events.csv (ours and the file's), gait.json, cycles.csv (101 points per joint and cycle)
    and plots/cycles.png; summary.json's phases agree with the events (a walk: one contact
    phase) and name the gait parameters."""
    import pandas as pd

    res, out = btk_fit
    ev = pd.read_csv(out / "events.csv")
    assert list(ev.columns) == ["time", "frame", "side", "event", "source"]
    assert set(ev.source) == {"plates", "markers", "file"}
    assert (ev.source == "file").sum() == 12
    assert (ev.frame == res.trial.first_frame + np.round(ev.time * res.trial.rate)).all()
    gait = json.loads((out / "gait.json").read_text())
    assert gait["left"]["n_cycles"] == 2 and gait["right"]["n_cycles"] == 3
    assert 110 < gait["both"]["cadence_steps_min"] < 125
    assert all(abs(r["difference_frames"]) <= 2 for r in gait["file_events"])
    cyc = pd.read_csv(out / "cycles.csv")
    n_cycles = cyc.groupby(["side", "cycle", "joint"]).size()
    assert (n_cycles == 101).all()
    assert {"knee_l", "ankle_r"} <= set(cyc.joint)
    knee = cyc[(cyc.joint == "knee_l") & (cyc.cycle == 1)]
    assert 50 < knee.flexion_deg.max() < 75  # swing-phase knee flexion of a walk
    # the moments where the plates measure the stance (and in swing): the push-off's plantarflexor
    # moment of a walk, 1.2-1.6 N m/kg, and no moment at all in a stance off the plates
    ankle = cyc[cyc.joint == "ankle_l"].groupby("cycle").flexion_moment_n_m_kg
    peaks = ankle.max()
    assert peaks.notna().any() and 1.0 < peaks.max() < 1.8, peaks
    assert cyc.flexion_moment_n_m_kg.isna().any()
    assert (out / "plots" / "cycles.png").is_file()
    s = json.loads((out / "summary.json").read_text())
    assert [p["kind"] for p in s["phases"]] == ["contact"]
    assert s["events"]["file_events_matched"] == 12 and s["events"]["max_difference_frames"] <= 2
    assert s["gait"]["both"]["walking_speed_m_s"] == pytest.approx(1.16, abs=0.05)


def test_walk_residuals_are_measured_where_the_fit_is_referenced(btk_fit):
    """The kinetics take the feet's contacts from the same events: the residual is known only
    where every loaded foot stands on a plate, and the fit's reference covers those frames
    (1.18-2.03 s: the right heel marker 4.5 cm behind plate 1's edge counts, the plate's centre
    of pressure being under that foot). Inside it the residual force after the fit is the
    plates' force error the reference allows for (3.7 and 5.8 % of plates 1 and 2's vertical
    force), to under 1 % of body weight; nowhere is it above 40 N (RRA's guideline is 10-25 N;
    the independent fit's peak is 159 N)."""
    res, _ = btk_fit
    f = res.kinetics().after.force
    known = np.isfinite(f).all(axis=1)
    assert known.sum() > 80
    (a, b, _), = res.reference_intervals
    assert round(res.time[a], 2) == 1.18 and round(res.time[b - 1], 2) == 2.03
    k = res.force_bias[a][0]
    assert k[:, 2] == pytest.approx([0.037, 0.058], abs=0.01)
    beyond = np.linalg.norm(f - res.bias_force(), axis=-1)
    weight = res.model.mass * res.gravity
    assert np.nanmax(beyond[a:b]) < 0.01 * weight
    before = np.linalg.norm(res.kinetics().before.force, axis=-1)
    after = np.linalg.norm(f, axis=-1)
    assert np.nanmax(after) < 40.0 < np.nanmax(before)
    print("peak after, before:", np.nanmax(after), np.nanmax(before))


def test_events_command(tmp_path):
    from mocap_fit.cli import main

    require_corpus()
    res = CliRunner().invoke(main, ["events", str(C3D_DIR / BTK), "--csv",
                                    str(tmp_path / "e.csv")])
    assert res.exit_code == 0, res.output
    assert "12 of 12 matched, within 2 frames" in res.output
    assert (tmp_path / "e.csv").read_text().startswith("time,frame,side,event,source\n")
    again = CliRunner().invoke(main, ["events", str(C3D_DIR / BTK), "--csv",
                                      str(tmp_path / "e.csv")])
    assert again.exit_code == 2 and "already exists" in again.output
    jump = CliRunner().invoke(main, ["events", str(C3D_DIR / JUMP2), "--config", "helen_hayes"])
    assert jump.exit_code == 0 and "2 of 2 matched, within 1 frames" in jump.output
    # the plates' thresholds are an option: 40 N on, 20 N off still times the btk walk's events
    firm = CliRunner().invoke(main, ["events", str(C3D_DIR / BTK), "--plate-threshold", "40:20"])
    assert firm.exit_code == 0 and "12 of 12 matched, within 2 frames" in firm.output
    bad = CliRunner().invoke(main, ["events", str(C3D_DIR / BTK), "--plate-threshold", "5:9"])
    assert bad.exit_code == 2 and "--plate-threshold" in bad.output


def test_simulated_jump_writes_its_events_to_c3d(tmp_path):
    """The simulator writes its true take-off and landing into the C3D EVENT group as Vicon
    does; ezc3d and our reader read them back; the detected ones are within a frame."""
    from mocap_fit.model import BodyModel
    from mocap_fit.simulate import simulate

    simulate("jump", tmp_path / "j.c3d", seed=2)
    tr = load_trial(tmp_path / "j.c3d")
    assert [e.kind for e in tr.events] == ["Take-Off", "Landing"]
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(tmp_path / "j.c3d"))
    ev = c["parameters"]["EVENT"]
    assert list(ev["LABELS"]["value"]) == ["Take-Off", "Landing"]
    times = np.asarray(ev["TIMES"]["value"])
    assert np.allclose(times[1], [e.time for e in tr.events], atol=1e-6)
    ours = trial_events(tr, model=BodyModel.from_json(tmp_path / "j_model.json"))
    rows = compare_events(tr.events, ours, tr.rate)
    assert all(abs(r["difference_frames"]) <= 1 for r in rows), rows


def test_bad_event_groups_warn_and_name_it(tmp_path, monkeypatch):
    """Events outside the trial and an EVENT group whose arrays disagree in size each give a
    warning that names them, never a traceback; a foot marker missing through a stance is named
    by the events."""
    from mocap_fit.io import c3d_reader

    require_corpus()
    path = C3D_DIR / BTK
    real = c3d_reader.read_raw_c3d

    def edited(edit):
        def read(p):
            raw = real(p)
            edit(raw.params["EVENT"])
            return raw
        monkeypatch.setattr(c3d_reader, "read_raw_c3d", read)
        return load_trial(path)

    def outside(ev):
        t = np.asarray(ev["TIMES"], dtype=np.float32).copy()
        t[1] = 9.0  # seconds of event 1: after the trial's end (4.62 s)
        ev["TIMES"] = t

    tr = edited(outside)
    assert any(w.startswith("EVENT 1 (Left Foot Strike) at 9.000 s of the capture lies outside "
                            "the trial") for w in tr.warnings), tr.warnings
    assert len(tr.events) == 11

    def short(ev):
        ev["CONTEXTS"] = ev["CONTEXTS"][:5]

    tr = edited(short)
    assert any("EVENT group: its arrays disagree in size" in w and "CONTEXTS 5" in w
               for w in tr.warnings), tr.warnings
    assert len(tr.events) == 5
    monkeypatch.undo()
    tr = load_trial(path)
    idx = tr.index()
    tr.markers[100:170, idx["LHEE"]] = np.nan  # the left heel through a stance
    warns: list[str] = []
    _events(tr, BTK, warns)
    assert any(w.startswith("events: marker LHEE is missing from 1.00 to 1.69 s") for w in warns)


def test_progression_of_a_walk():
    require_corpus()
    tr = load_trial(C3D_DIR / BTK)
    gm = event_markers(tr, config=load_config("pig_fullbody"))
    dirn, speed = progression(gm.pelvis, tr.rate)
    assert speed == pytest.approx(1.16, abs=0.03)
    assert np.allclose(np.linalg.norm(dirn, axis=1), 1.0)
    assert (dirn[:, 0] > 0.95).all()  # the btk subject walks along +x


def test_plate_hysteresis_against_a_loop():
    """The vectorised hysteresis equals the sample-by-sample rule: on at ON, off below OFF."""
    from mocap_fit.fit.events import _hysteresis

    rng = np.random.default_rng(7)
    fz = 30.0 + 28.0 * np.sin(np.arange(5000) / 80.0) + rng.normal(scale=4.0, size=5000)
    for on, off in ((20.0, 10.0), (30.0, 30.0), (5.0, 1.0)):
        state, want = bool(fz[0] >= on), np.zeros(len(fz), dtype=bool)
        for i, f in enumerate(fz):
            state = (f >= off) if state else (f >= on)
            want[i] = state
        assert np.array_equal(_hysteresis(fz, on, off), want)
        assert 0.05 < want.mean() < 0.95
