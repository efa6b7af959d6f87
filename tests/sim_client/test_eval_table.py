"""`sparc eval-table`: methods named from the reports, one column each."""

import json

from sim_client.eval_table import method, table


def _report(path, delay, committed, guidance, k):
    path.write_text(json.dumps({
        "delay": delay, "committed_passed": committed, "guidance": guidance,
        "weights_hash": "abcdef0123", "tasks": {"lift": {
            "successes": k, "episodes": 10, "wilson95": [0.1, 0.9]}}}))
    return path


def test_columns_by_delay_and_method(tmp_path):
    paths = [_report(tmp_path / "a.json", 4, False, "none", 3),
             _report(tmp_path / "b.json", 0, False, "none", 9),
             _report(tmp_path / "c.json", 4, True, "none", 8),
             _report(tmp_path / "d.json", 4, True, "rtc", 6)]
    assert [method(json.loads(p.read_text())) for p in paths] == [
        "naive", "lockstep", "trained", "rtc"]
    lines = table(paths).splitlines()
    assert lines[0].startswith("| task | d=0 lockstep (abcdef01) | d=4 naive")
    assert lines[2] == "| lift | 9/10 [10–90] | 3/10 [10–90] | 6/10 [10–90] | 8/10 [10–90] |"
    assert lines[3].endswith("| b.json | a.json | d.json | c.json |")


def test_reanchored_replays_get_their_own_column(tmp_path):
    plain = json.loads(_report(tmp_path / "a.json", 4, False, "none", 3).read_text())
    assert method({**plain, "reanchor": True}) == "naive re-anchored"
    assert method({**plain, "reanchor": False}) == "naive"  # and files from before the key
    assert method({**plain, "delay": 0, "reanchor": True}) == "lockstep"  # nothing to shift
    path = tmp_path / "e.json"
    path.write_text(json.dumps({**plain, "reanchor": True}))
    assert "d=4 naive re-anchored (abcdef01)" in table([tmp_path / "a.json", path])


def test_slowed_replays_say_so(tmp_path):
    plain = json.loads(_report(tmp_path / "a.json", 4, False, "none", 3).read_text())
    assert method({**plain, "reanchor": True, "slowdown": 2.0}) == "naive re-anchored slowed x2"
    assert method({**plain, "delay": 0, "slowdown": 1.5}) == "lockstep slowed x1.5"
    assert method({**plain, "slowdown": 1.0}) == "naive"


def test_queued_replays_say_how_many_were_in_flight(tmp_path):
    plain = json.loads(_report(tmp_path / "a.json", 9, False, "none", 3).read_text())
    queued = {**plain, "reanchor": True, "queue": True, "max_in_flight": 2}
    assert method(queued) == "naive re-anchored queued, 2 in flight"
    assert method({**queued, "max_in_flight": 0}).endswith("queued, auto in flight")
    coded = {**queued, "codec": {"name": "sparc", "options": {}}}
    assert method(coded) == "naive re-anchored queued, 2 in flight on sparc frames"
    looking = {**queued, "look_before_grip": True}
    assert method(looking) == "naive re-anchored queued, 2 in flight, looks before gripping"
    assert method({**queued, "look_before_grip": False}) == method(queued)


def test_frames_of_two_codec_weights_or_settings_get_their_own_columns(tmp_path):
    plain = json.loads(_report(tmp_path / "a.json", 0, False, "none", 3).read_text())
    old = {**plain, "codec": {"name": "sparc", "options": {}, "weights_hash": "d2c76d2c7fd0"}}
    new = {**plain, "codec": {"name": "sparc", "options": {"weights": "sparc"},
                              "weights_hash": "d4cba0388aef"}}
    assert method(old) == "lockstep on sparc (d2c76d2c) frames"
    assert method(new) == "lockstep on sparc (d4cba038) frames"
    h264 = {**plain, "codec": {"name": "h264", "options": {"crf": 46}, "weights_hash": ""}}
    assert method(h264) == "lockstep on h264 crf=46 frames"
    for name, report in {"old": old, "new": new}.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(report))
    md = table([tmp_path / "old.json", tmp_path / "new.json"])
    assert "old.json" in md and "new.json" in md  # two columns, neither hides the other


def test_reports_with_other_flow_steps_get_their_own_column(tmp_path):
    plain = json.loads(_report(tmp_path / "a.json", 0, False, "none", 9).read_text())
    assert method({**plain, "flow_steps": 5}) == "lockstep, 5 flow steps"
    assert method({**plain, "flow_steps": None}) == "lockstep"  # files from before the key
    paths = []
    for steps, k in ((5, 8), (10, 7)):
        path = tmp_path / f"f{steps}.json"
        path.write_text(json.dumps({**plain, "flow_steps": steps,
                                    "tasks": {"lift": {**plain["tasks"]["lift"],
                                                       "successes": k}}}))
        paths.append(path)
    lines = table(paths).splitlines()
    assert "lockstep, 10 flow steps" in lines[0] and "lockstep, 5 flow steps" in lines[0]
    assert lines[2].count("/10") == 2
