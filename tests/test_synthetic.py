"""Tests for the synthetic WOMD generator (mtr_kinematic.synthetic, tools/make_synthetic_womd.py)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from waymo_open_dataset.protos import scenario_pb2

from mtr_kinematic import synthetic as syn
from mtr_kinematic.data import stats as scene_stats
from mtr_kinematic.data.preprocess import scenario_to_sample
from mtr_kinematic.data.tfrecord import iter_tfrecord
from mtr_kinematic.synthetic import SCENE_RANGES, MotionRealism

sys.path.insert(0, str(Path(__file__).resolve().parent / "fixtures"))
from mtr_kinematic.testing.fingerprints import fingerprint_differences, scenario_fingerprint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SEED = 11
N_SCEN = 10
VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3


@pytest.fixture(scope="module")
def scenarios():
    """Scenes of the ``simple`` preset (one road or intersection, bicycle model, no noise)."""
    return [syn.generate_scenario(SEED, i, preset="simple") for i in range(N_SCEN)]


def _states(track) -> np.ndarray:
    """(91, 10) = x, y, z, length, width, height, heading, vx, vy, valid."""
    return np.array(
        [
            [
                s.center_x,
                s.center_y,
                s.center_z,
                s.length,
                s.width,
                s.height,
                s.heading,
                s.velocity_x,
                s.velocity_y,
                float(s.valid),
            ]
            for s in track.states
        ]
    )


def _polyline(feature) -> np.ndarray:
    kind = feature.WhichOneof("feature_data")
    msg = getattr(feature, kind)
    pts = msg.polyline if kind in ("lane", "road_line", "road_edge") else msg.polygon
    return np.array([[p.x, p.y, p.z] for p in pts])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------ determinism and I/O


def test_same_seed_same_bytes_and_indices_differ():
    a = syn.generate_scenario(3, 7).SerializeToString()
    b = syn.generate_scenario(3, 7).SerializeToString()
    assert a == b
    assert syn.generate_scenario(3, 8).SerializeToString() != a
    assert syn.generate_scenario(4, 7).SerializeToString() != a


FINGERPRINTS = REPO / "tests" / "fixtures" / "synthetic_fingerprints.json"


def _regression_scenarios():
    from make_synthetic_fingerprints import SCENARIOS, key

    return [(key(a), a) for a in SCENARIOS]


@pytest.mark.parametrize("name,args", _regression_scenarios(), ids=[k for k, _ in _regression_scenarios()])
def test_scenarios_match_their_fingerprints(name, args):
    """A regression check, not a property: today's scenarios against the fingerprints written by
    ``tests/fixtures/make_synthetic_fingerprints.py`` (the generator of commit c2e3235, whose bytes these are on the
    machine that wrote them). Non-float fields must match exactly, floats to a tolerance that holds across BLAS
    kernels (``mtr_kinematic/testing/fingerprints.py`` says why it is enough). A change that alters the scenarios on purpose
    reruns that script and says so in its commit message."""
    want = json.loads(FINGERPRINTS.read_text())[name]
    assert fingerprint_differences(scenario_fingerprint(syn.generate_scenario(*args)), want) == []


def test_fingerprint_tolerates_rounding_and_catches_changes():
    """The fingerprint's tolerance lies between the two: one float32 ulp on a size and 1e-12 m on every coordinate
    pass; 1 mm on one coordinate, one more vertex or another object type fail."""
    sc = syn.generate_scenario(0, 1, "training", "womd")
    want = scenario_fingerprint(sc)

    rounded = scenario_pb2.Scenario.FromString(sc.SerializeToString())
    for track in rounded.tracks:
        for s in track.states:
            if s.HasField("center_x"):  # only fields that are set: setting one changes the exact part
                s.center_x += 1e-12
                s.center_y -= 1e-12
            if s.HasField("length"):
                s.length = float(np.nextafter(np.float32(s.length), np.float32(np.inf)))
    assert fingerprint_differences(scenario_fingerprint(rounded), want) == []

    moved = scenario_pb2.Scenario.FromString(sc.SerializeToString())
    moved.tracks[3].states[40].center_x += 1e-3
    problems = fingerprint_differences(scenario_fingerprint(moved), want)
    assert problems and {p.split(":")[0].rsplit(".", 1)[0] for p in problems} == {"tracks.states.center_x"}, problems

    extra = scenario_pb2.Scenario.FromString(sc.SerializeToString())
    lane = next(f for f in extra.map_features if f.WhichOneof("feature_data") == "lane").lane
    lane.polyline.add(x=lane.polyline[-1].x, y=lane.polyline[-1].y, z=lane.polyline[-1].z)
    assert any("non-float" in p for p in fingerprint_differences(scenario_fingerprint(extra), want))

    retyped = scenario_pb2.Scenario.FromString(sc.SerializeToString())
    retyped.tracks[0].object_type = 3 if retyped.tracks[0].object_type != 3 else 1
    assert fingerprint_differences(scenario_fingerprint(retyped), want) == [
        "the non-float fields (ids, types, valid flags, enums, float counts) differ"
    ]


def _openblas_architecture(env: dict) -> str | None:
    """The OpenBLAS kernel NumPy runs under ``env`` (threadpoolctl's ``architecture``), or None without OpenBLAS."""
    code = (
        "import json, numpy, threadpoolctl; print(json.dumps([i.get('architecture') for i in "
        "threadpoolctl.threadpool_info() if i.get('internal_api') == 'openblas']))"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    archs = json.loads(out)
    return archs[0] if archs else None


def _other_kernel(parent: str) -> dict:
    """OPENBLAS_CORETYPE (and OPENBLAS_L2_SIZE) of a kernel this CPU runs that is not ``parent``: generic ones first,
    which every CPU of the architecture supports."""
    import platform

    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64"):
        flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
        candidates = (["Haswell"] if " avx2" in flags else []) + ["Sandybridge", "Prescott"]
    elif machine in ("aarch64", "arm64"):
        candidates = ["ARMV8", "CORTEXA57"]
    else:
        pytest.skip(f"no known OpenBLAS kernel names for {machine}")
    name = next(c for c in candidates if c.lower() != parent.lower())
    return {"OPENBLAS_CORETYPE": name, **({"OPENBLAS_L2_SIZE": "512"} if name == "Haswell" else {})}


def test_fingerprints_hold_under_another_blas_kernel():
    """The regression check passes in a subprocess whose NumPy runs another OpenBLAS kernel than this process
    (the case where byte hashes failed: Haswell with OPENBLAS_L2_SIZE=512 on an AVX-512 machine)."""
    pytest.importorskip("threadpoolctl", reason="threadpoolctl is in requirements/lock.txt (bash scripts/setup_env.sh)")
    parent = _openblas_architecture(dict(os.environ))
    if parent is None:
        pytest.skip("NumPy is not linked against OpenBLAS here")
    env = {**os.environ, **_other_kernel(parent)}
    child = _openblas_architecture(env)
    assert child is not None and child.lower() != parent.lower(), (parent, child, env["OPENBLAS_CORETYPE"])
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            str(Path(__file__)),
            "-k",
            "test_scenarios_match_their_fingerprints",
        ],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, (parent, child, result.stdout[-3000:])
    assert f"{len(_regression_scenarios())} passed" in result.stdout


def test_shards_identical_across_worker_counts_and_round_trip(tmp_path):
    one = syn.write_synthetic_shards(tmp_path / "w1", 5, num_shards=2, seed=SEED, workers=1)
    two = syn.write_synthetic_shards(tmp_path / "w2", 5, num_shards=2, seed=SEED, workers=2)
    assert [p.name for p in one] == ["training.tfrecord-00000-of-00002", "training.tfrecord-00001-of-00002"]
    assert [p.read_bytes() for p in one] == [p.read_bytes() for p in two]
    # Contiguous blocks of indices, 3 + 2, each record equal to the directly generated scenario.
    got = [[rec for _, rec in iter_tfrecord(p)] for p in one]
    assert [len(g) for g in got] == [3, 2]
    flat = got[0] + got[1]
    for i, rec in enumerate(flat):
        assert scenario_pb2.Scenario.FromString(rec) == syn.generate_scenario(SEED, i)
    assert sorted(x.name for x in (tmp_path / "w1").iterdir()) == [p.name for p in one]  # no temp files


def test_scenario_ids_unique_hex16(scenarios):
    ids = [s.scenario_id for s in scenarios]
    assert all(re.fullmatch(r"[0-9a-f]{16}", i) for i in ids)
    assert len(set(ids)) == len(ids)
    assert len({syn.scenario_id_for(s, i) for s in range(3) for i in range(200)}) == 600


def test_bad_arguments_have_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="split='train' is not one of"):
        syn.generate_scenario(0, 0, split="train")
    with pytest.raises(ValueError, match="seed and index must be >= 0"):
        syn.generate_scenario(0, -1)
    with pytest.raises(ValueError, match="num_shards must be >= 1"):
        syn.write_synthetic_shards(tmp_path, 3, num_shards=0)
    with pytest.raises(ValueError, match="preset='city' is not one of"):
        syn.generate_scenario(0, 0, preset="city")
    with pytest.raises(ValueError, match="realism='high' is not one of"):
        syn.generate_scenario(0, 0, realism="high")
    with pytest.raises(ValueError, match="MotionRealism.lane_change_prob must be"):
        MotionRealism(lane_change_prob=-0.1)


# ------------------------------------------------------------------ proto validity


def test_time_axis_and_tracks(scenarios):
    for sc in scenarios:
        assert list(sc.timestamps_seconds) == pytest.approx([t / 10 for t in range(91)], abs=1e-9)
        assert sc.current_time_index == 10
        assert len(sc.tracks) >= 5
        ids = [t.id for t in sc.tracks]
        assert len(set(ids)) == len(ids)
        for tr in sc.tracks:
            assert len(tr.states) == 91
            assert tr.object_type in (VEHICLE, PEDESTRIAN, CYCLIST)
            st = _states(tr)
            invalid = st[:, 9] == 0
            assert np.all(st[invalid, :9] == 0), "invalid states must be all-zero"
            valid = ~invalid
            if valid.any():
                assert np.all(np.abs(st[valid, 6]) <= np.pi + 1e-6), "heading wrapped to [-pi, pi]"
                assert np.all(st[valid, 3:6] > 0.2)
        sdc = sc.tracks[sc.sdc_track_index]
        assert sdc.object_type == VEHICLE
        assert all(s.valid for s in sdc.states)


def test_box_dimensions_per_type(scenarios):
    dims = {VEHICLE: [], PEDESTRIAN: [], CYCLIST: []}
    for sc in scenarios:
        for tr in sc.tracks:
            st = _states(tr)
            dims[tr.object_type].append(st[st[:, 9] > 0, 3:6])
    veh, ped, cyc = (np.concatenate(dims[k]) for k in (VEHICLE, PEDESTRIAN, CYCLIST))
    assert 3.5 < np.median(veh[:, 0]) < 6.0 and 1.7 < np.median(veh[:, 1]) < 2.5
    assert np.all(ped[:, 0] < 1.3) and np.all(ped[:, 2] > 1.3)
    assert np.all((cyc[:, 0] > 1.4) & (cyc[:, 0] < 2.1))


def test_tracks_to_predict_and_objects_of_interest(scenarios):
    ttp_types = set()
    for sc in scenarios:
        n = len(sc.tracks)
        idx = [r.track_index for r in sc.tracks_to_predict]
        assert 1 <= len(idx) <= 8 and len(set(idx)) == len(idx)
        for r in sc.tracks_to_predict:
            assert 0 <= r.track_index < n
            assert r.difficulty in (1, 2)
            st = _states(sc.tracks[r.track_index])
            assert st[10, 9] == 1, "tracks to predict are valid at the current step"
            assert st[11:, 9].mean() >= 0.5, "tracks to predict have a future"
            ttp_types.add(sc.tracks[r.track_index].object_type)
        track_ids = {t.id for t in sc.tracks}
        assert set(sc.objects_of_interest) <= track_ids
        assert len(sc.objects_of_interest) in (0, 2)
    assert ttp_types == {VEHICLE, PEDESTRIAN, CYCLIST}, f"types to predict not mixed: {ttp_types}"
    assert any(len(sc.objects_of_interest) == 2 for sc in scenarios)


def test_validity_gaps_occur(scenarios):
    kinds = {"late": 0, "early": 0, "gap": 0}
    for sc in scenarios:
        for tr in sc.tracks:
            v = _states(tr)[:, 9] > 0
            if not v.any():
                continue
            first, last = np.argmax(v), 90 - np.argmax(v[::-1])
            kinds["late"] += first > 0
            kinds["early"] += last < 90
            kinds["gap"] += not v[first : last + 1].all()
    assert all(c > 0 for c in kinds.values()), kinds


def test_map_features_consistent(scenarios):
    for sc in scenarios:
        feats = {f.id: f for f in sc.map_features}
        assert len(feats) == len(sc.map_features), "map feature ids unique"
        kinds = {fid: f.WhichOneof("feature_data") for fid, f in feats.items()}
        lanes = {fid for fid, k in kinds.items() if k == "lane"}
        lines_edges = {fid for fid, k in kinds.items() if k in ("road_line", "road_edge")}
        assert lanes and any(k == "road_edge" for k in kinds.values())
        for fid, f in feats.items():
            kind = kinds[fid]
            if kind == "stop_sign":
                assert set(f.stop_sign.lane) <= lanes and len(f.stop_sign.lane) >= 1
                continue
            pts = _polyline(f)
            if kind in ("crosswalk", "speed_bump"):
                assert len(pts) == 4
                continue
            step = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
            assert len(pts) >= 2
            assert step.max() <= 0.5 + 1e-6, f"{kind} {fid}: spacing {step.max():.3f} m > 0.5 m"
            assert step.min() > 0.2, f"{kind} {fid}: duplicate points"
            if kind != "lane":
                continue
            lane = f.lane
            assert lane.speed_limit_mph > 0 and lane.type in (1, 2, 3)
            for e in lane.exit_lanes:
                assert e in lanes and fid in feats[e].lane.entry_lanes
                assert np.linalg.norm(pts[-1, :2] - _polyline(feats[e])[0, :2]) < 0.05, "exit lane starts at the end"
            for e in lane.entry_lanes:
                assert e in lanes and fid in feats[e].lane.exit_lanes
            for nb in list(lane.left_neighbors) + list(lane.right_neighbors):
                assert nb.feature_id in lanes
                assert 0 <= nb.self_start_index <= nb.self_end_index < len(pts)
                assert nb.neighbor_end_index < len(feats[nb.feature_id].lane.polyline)
            for b in list(lane.left_boundaries) + list(lane.right_boundaries):
                assert b.boundary_feature_id in lines_edges
                assert 0 <= b.lane_start_index <= b.lane_end_index < len(pts)
        assert len(sc.dynamic_map_states) == 91
        for dms in sc.dynamic_map_states:
            for ls in dms.lane_states:
                assert ls.lane in lanes and 1 <= ls.state <= 8


def test_map_spacing_matches_real_womd(scenarios, womd_scenario_path):
    """Median point spacing of lane centres is WOMD-like (the real file has ~0.5 m)."""
    from waymo_open_dataset.protos import scenario_pb2 as pb

    real = pb.Scenario.FromString(next(iter_tfrecord(womd_scenario_path))[1])

    def median_spacing(sc):
        steps = [
            np.linalg.norm(np.diff(_polyline(f)[:, :2], axis=0), axis=1)
            for f in sc.map_features
            if f.WhichOneof("feature_data") == "lane" and len(f.lane.polyline) > 1
        ]
        return float(np.median(np.concatenate(steps)))

    real_med = median_spacing(real)
    assert 0.45 < real_med <= 0.5
    for sc in scenarios[:3]:
        assert abs(median_spacing(sc) - real_med) < 0.05


def test_layout_variety():
    """simple preset, across a few scenarios: intersections (connectors), curved roads, lights, stop signs, crosswalks."""
    seen = {
        "connector": False,
        "curved": False,
        "signal": False,
        "stop_sign": False,
        "crosswalk": False,
        "speed_bump": False,
        "lane_change_neighbors": False,
    }
    for i in range(16):
        sc = syn.generate_scenario(SEED + 1, i, preset="simple")
        for f in sc.map_features:
            k = f.WhichOneof("feature_data")
            if k in ("stop_sign", "crosswalk", "speed_bump"):
                seen[k] = True
            if k == "lane":
                if f.lane.entry_lanes and f.lane.exit_lanes:
                    seen["connector"] = True
                if f.lane.left_neighbors:
                    seen["lane_change_neighbors"] = True
                p = _polyline(f)[:, :2]
                if len(p) > 60:
                    h = np.arctan2(*np.diff(p, axis=0).T[::-1])
                    if abs(_wrap(h[-1] - h[0])) > np.deg2rad(20):
                        seen["curved"] = True
        if any(len(d.lane_states) for d in sc.dynamic_map_states):
            seen["signal"] = True
    assert all(seen.values()), seen


# ------------------------------------------------------------------ kinematics


def test_vehicle_kinematics_plausible(scenarios):
    n_checked = 0
    for sc in scenarios:
        for tr in sc.tracks:
            if tr.object_type not in (VEHICLE, CYCLIST):
                continue
            st = _states(tr)
            v = st[:, 9] > 0
            both = v[1:] & v[:-1]
            speed = np.hypot(st[:, 7], st[:, 8])
            assert speed[v].max() < 35.0
            if tr.object_type == CYCLIST:
                assert speed[v].max() < 10.0
            acc = np.diff(speed) / 0.1
            assert np.all(acc[both] <= syn.MAX_ACCEL + 1e-3) and np.all(
                acc[both] >= -syn.MAX_DECEL - 1e-3
            )  # float32 fields
            yaw_rate = _wrap(np.diff(st[:, 6])) / 0.1
            assert np.all(np.abs(yaw_rate[both]) < 1.0)
            lat_acc = np.abs(yaw_rate * 0.5 * (speed[1:] + speed[:-1]))
            assert np.all(lat_acc[both] < 5.0), f"lateral acceleration {lat_acc[both].max():.1f} m/s^2"
            moving = v & (speed > 1.0)
            if moving.any():
                err = _wrap(np.arctan2(st[moving, 8], st[moving, 7]) - st[moving, 6])
                assert np.degrees(np.abs(err)).max() < 1.0, "heading follows the velocity direction"
            # Positions integrate the velocities (trapezoid, dt = 0.1 s).
            disp = np.diff(st[:, :2], axis=0)
            pred = 0.05 * (st[1:, 7:9] + st[:-1, 7:9])
            assert np.abs(disp - pred)[both].max() < 0.1
            n_checked += 1
    assert n_checked > 50


def test_pedestrians_walk(scenarios):
    speeds = []
    for sc in scenarios:
        for tr in sc.tracks:
            if tr.object_type == PEDESTRIAN:
                st = _states(tr)
                speeds.append(np.hypot(st[st[:, 9] > 0, 7], st[st[:, 9] > 0, 8]))
    speeds = np.concatenate(speeds)
    assert speeds.max() < 3.0
    assert np.median(speeds[speeds > 0.3]) == pytest.approx(1.25, abs=0.5)


def test_traffic_is_moving_and_stopping(scenarios):
    """Speed changes: some vehicles brake to a stop or accelerate by >= 3 m/s within the scenario."""
    changes = []
    for sc in scenarios:
        for tr in sc.tracks:
            if tr.object_type == VEHICLE:
                st = _states(tr)
                sp = np.hypot(st[st[:, 9] > 0, 7], st[st[:, 9] > 0, 8])
                if len(sp) > 20:
                    changes.append(sp.max() - sp.min())
    changes = np.array(changes)
    assert (changes > 3.0).sum() >= 10


# ------------------------------------------------------------------ testing split and tool


def test_testing_split_has_no_future():
    train = syn.generate_scenario(SEED, 2, split="training")
    test = syn.generate_scenario(SEED, 2, split="testing")
    assert test.scenario_id == train.scenario_id
    for a, b in zip(train.tracks, test.tracks):
        assert len(b.states) == 91
        assert not any(s.valid for s in b.states[11:])
        assert list(b.states[:11]) == list(a.states[:11])
    assert list(test.tracks_to_predict) == list(train.tracks_to_predict)
    assert all(len(d.lane_states) == 0 for d in test.dynamic_map_states[11:])


def test_tool_runs_from_any_directory(tmp_path):
    out = tmp_path / "out"
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "make_synthetic_womd.py"),
            str(out),
            "--num-scenarios",
            "3",
            "--num-shards",
            "2",
            "--split",
            "testing",
            "--workers",
            "1",
            "--no-progress",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "wrote 3 testing scenarios" in res.stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == ["testing.tfrecord-00000-of-00002", "testing.tfrecord-00001-of-00002"]
    recs = [scenario_pb2.Scenario.FromString(r) for n in names for _, r in iter_tfrecord(out / n)]
    assert len(recs) == 3
    assert recs[0] == syn.generate_scenario(2, 0, split="testing")  # testing default seed is 2
    simple = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "make_synthetic_womd.py"),
            str(tmp_path / "simple"),
            "--num-scenarios",
            "1",
            "--preset",
            "simple",
            "--seed",
            "4",
            "--no-progress",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "preset simple" in simple.stdout
    (rec,) = [r for _, r in iter_tfrecord(tmp_path / "simple" / "training.tfrecord-00000-of-00001")]
    assert scenario_pb2.Scenario.FromString(rec) == syn.generate_scenario(4, 0, preset="simple")
    bad = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_synthetic_womd.py"), str(out), "--num-shards", "0"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "--num-shards must be >= 1" in bad.stderr


# ------------------------------------------------------------------ default preset: WOMD-like city scenes

CITY_SEED = 21
N_CITY = 4


@pytest.fixture(scope="module")
def city():
    """A handful of default-preset scenes with their preprocessed samples and statistics."""
    protos = [syn.generate_scenario(CITY_SEED, i) for i in range(N_CITY)]
    samples = [scenario_to_sample(p)[0] for p in protos]
    return protos, samples, [scene_stats.scene_stats(s) for s in samples]


def test_city_statistics_inside_documented_ranges(city):
    """Every per-scene statistic of docs/synthetic.md's range table (SCENE_RANGES) holds for every scene."""
    _, _, stats = city
    for st in stats:
        for name, (lo, hi) in SCENE_RANGES.items():
            if name in st.scalars:
                value = st.scalars[name]
            else:  # a pooled statistic: its median over the scene
                values = st.pooled[name]
                assert len(values), f"{st.scenario_id}: no values for {name}"
                value = float(np.median(values))
            assert lo <= value <= hi, f"{st.scenario_id}: {name} = {value:.4g} outside [{lo}, {hi}]"
    # Parked vehicles: most are exactly still, as in WOMD (pooled over the scenes: few of them are noisy).
    static = np.concatenate([st.pooled["jitter_static_vehicle"] for st in stats])
    assert len(static) > 100 and np.median(static) < 0.005


def test_city_scenes_are_womd_sized(city):
    """Many static tracks, several intersections' worth of map, the 768-polyline budget exceeded somewhere."""
    protos, _, stats = city
    assert max(st.scalars["polylines_20"] for st in stats) > 768
    assert all(st.scalars["static_vehicle"] >= 1 for st in stats)
    kinds = set()
    for sc in protos:
        kinds |= {f.WhichOneof("feature_data") for f in sc.map_features}
        n_junction = sum(
            1
            for f in sc.map_features
            if f.WhichOneof("feature_data") == "lane"
            and len(f.lane.entry_lanes) == 1
            and len(f.lane.exit_lanes) == 1
            and abs(_heading_change(f)) > np.deg2rad(60)
        )
        assert n_junction >= 2, "turn connectors at the intersections"
    assert {"lane", "road_line", "road_edge", "crosswalk"} <= kinds
    assert kinds & {"stop_sign", "driveway", "speed_bump"}


def _heading_change(feature) -> float:
    p = _polyline(feature)[:, :2]
    h = np.arctan2(*np.diff(p, axis=0).T[::-1])
    return float(_wrap(h[-1] - h[0]))


def test_city_vehicles_stay_on_the_mapped_network(city):
    """Every valid state of a moving vehicle is within 2.5 m of a lane centre point; the SDC is on the map
    for all 91 steps."""
    protos, samples, _ = city
    for sc, sample in zip(protos, samples):
        mp = sample["map_infos"]
        lane_xy = np.concatenate([mp["all_polylines"][a:b, :2] for a, b in (e["polyline_index"] for e in mp["lane"])])
        trajs = sample["track_infos"]["trajs"]
        checked = 0
        for i, kind in enumerate(sample["track_infos"]["object_type"]):
            v = trajs[i, :, 9] > 0
            xy = trajs[i, v, :2].astype(np.float64)
            if kind != "TYPE_VEHICLE" or np.hypot(*(xy.max(0) - xy.min(0))) < 2.0:
                continue
            d = np.sqrt(((xy[:, None, :] - lane_xy[None, ::2, :]) ** 2).sum(-1)).min(axis=1)
            assert d.max() < 2.5, f"{sc.scenario_id} track {i}: {d.max():.2f} m from the nearest lane"
            checked += 1
        assert checked >= 5
        assert (
            trajs[sc.sdc_track_index, :, 9].all()
            and sample["track_infos"]["object_type"][sc.sdc_track_index] == "TYPE_VEHICLE"
        )


def test_city_tracks_to_predict_like_womd(city):
    protos, samples, stats = city
    types = set()
    for sc, sample, st in zip(protos, samples, stats):
        idx = [r.track_index for r in sc.tracks_to_predict]
        assert 1 <= len(idx) <= 8 and len(set(idx)) == len(idx)
        trajs = sample["track_infos"]["trajs"]
        for i in idx:
            assert trajs[i, 10, 9] == 1 and trajs[i, 11:, 9].mean() >= 0.5
        assert st.scalars["ttp_moving_share"] >= 0.5
        types |= {sc.tracks[i].object_type for i in idx}
        assert set(sc.objects_of_interest) <= {sc.tracks[i].id for i in idx}
    assert len(types) >= 2, f"tracks to predict of one type only: {types}"


def test_city_traffic_lights_consistent_with_motion(city):
    """Signal lanes are connector lanes; no vehicle enters a connector while its light is red."""
    protos, samples, _ = city
    n_signal_scenes = 0
    for sc, sample in zip(protos, samples):
        feats = {f.id: f for f in sc.map_features}
        states = {}
        for t, dms in enumerate(sc.dynamic_map_states):
            for ls in dms.lane_states:
                assert feats[ls.lane].lane.entry_lanes and feats[ls.lane].lane.exit_lanes
                states.setdefault(ls.lane, np.zeros(91, dtype=int))[t] = ls.state
        if not states:
            continue
        n_signal_scenes += 1
        trajs = sample["track_infos"]["trajs"]
        for lane_id, st in states.items():
            assert set(np.unique(st)) <= {4, 5, 6}  # STOP, CAUTION, GO
            start = _polyline(feats[lane_id])[0, :2]
            entry_heading = np.arctan2(*np.diff(_polyline(feats[lane_id])[:2, :2], axis=0)[0][::-1])
            direction = np.array([np.cos(entry_heading), np.sin(entry_heading)])
            for i, kind in enumerate(sample["track_infos"]["object_type"]):
                if kind != "TYPE_VEHICLE":
                    continue
                v = trajs[i, :, 9] > 0
                rel = trajs[i, :, :2] - start
                along = rel @ direction
                lateral = np.abs(rel @ np.array([-direction[1], direction[0]]))
                near = v & (lateral < 1.0)
                cross = np.flatnonzero(near[:-1] & near[1:] & (along[:-1] < -0.5) & (along[1:] >= -0.5))
                for t in cross:  # the front of the box would have crossed long before: only the centre is checked
                    assert st[t] != 4, f"{sc.scenario_id}: vehicle {i} crosses the stop line of {lane_id} on red at {t}"
    assert n_signal_scenes >= 1


def test_city_preprocessing_and_dataset_accept_every_scene(tmp_path):
    from easydict import EasyDict

    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.data.preprocess import preprocess_dataset

    syn.write_synthetic_shards(tmp_path / "raw" / "training", 3, num_shards=1, seed=CITY_SEED + 1)
    (report,) = preprocess_dataset(tmp_path / "raw", tmp_path / "out", splits=["training"], progress=False)
    assert report.errors == [] and report.written == 3
    cfg = EasyDict(
        {
            "DATASET": "WaymoDataset",
            "DATA_ROOT": str(tmp_path / "out"),
            "SPLIT_DIR": {"train": "processed_scenarios_training", "test": "processed_scenarios_training"},
            "INFO_FILE": {
                "train": "processed_scenarios_training_infos.pkl",
                "test": "processed_scenarios_training_infos.pkl",
            },
            "SAMPLE_INTERVAL": {"train": 1, "test": 1},
            "INFO_FILTER_DICT": {"filter_info_by_object_type": ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]},
            "POINT_SAMPLED_INTERVAL": 1,
            "NUM_POINTS_EACH_POLYLINE": 20,
            "VECTOR_BREAK_DIST_THRESH": 1.0,
            "NUM_OF_SRC_POLYLINES": 768,
            "CENTER_OFFSET_OF_MAP": [30.0, 0],
        }
    )
    ds = WaymoDataset(cfg, training=True)
    assert len(ds) == 3
    for k in range(3):
        item = ds[k]
        n = len(item["center_objects_type"])
        assert item["obj_trajs"].shape[0] == n and item["obj_trajs"].shape[2:] == (11, 29)
        assert item["map_polylines"].shape[0] == n and item["map_polylines"].shape[2:] == (20, 9)
        assert item["map_polylines"].shape[1] <= 768
        assert np.isfinite(item["obj_trajs"]).all() and np.isfinite(item["map_polylines"]).all()


def test_city_deterministic_and_realism_knobs():
    a = syn.generate_scenario(CITY_SEED, 7).SerializeToString(deterministic=True)
    assert a == syn.generate_scenario(CITY_SEED, 7).SerializeToString(deterministic=True)
    assert a != syn.generate_scenario(CITY_SEED, 8).SerializeToString(deterministic=True)
    # The same scene at three realism levels: the noise knobs order the measured jitter (second differences
    # also hold the true accelerations, ~0.01 m at 1 m/s^2, hence no zero for "clean").
    jitter = {}
    for level in ("clean", "womd", "noisy"):
        st = scene_stats.scene_stats(scenario_to_sample(syn.generate_scenario(CITY_SEED, 3, realism=level))[0])
        jitter[level] = float(np.median(st.pooled["jitter_moving_vehicle"]))
    assert jitter["clean"] < 0.75 * jitter["womd"] and jitter["womd"] < 0.75 * jitter["noisy"], jitter
    clean = syn.generate_scenario(CITY_SEED, 3, realism=MotionRealism.clean())
    checked = 0
    for tr in clean.tracks:
        st = _states(tr)
        moving = (st[:, 9] > 0) & (np.hypot(st[:, 7], st[:, 8]) > 2.0)
        if tr.object_type != VEHICLE or not moving.any():
            continue
        err = _wrap(np.arctan2(st[moving, 8], st[moving, 7]) - st[moving, 6])
        assert np.degrees(np.abs(err)).max() < 3.0, "without noise the heading follows the velocity"
        checked += 1
    assert checked >= 5
