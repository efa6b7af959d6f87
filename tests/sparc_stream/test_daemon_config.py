from __future__ import annotations

import argparse
import dataclasses

import pytest

from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.daemon_config import EdgeConfig, ServerConfig, SimConfig
from sparc_stream.session import ZenohConfig

CONFIGS = [EdgeConfig, ServerConfig, SimConfig]


def _parser(cls) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"sparc {cls.__name__}")
    add_dataclass_arguments(p, cls)
    return p


def _leaf_fields(cls):
    for f in dataclasses.fields(cls):
        if f.name == "zenoh":
            yield from dataclasses.fields(ZenohConfig)
        else:
            yield f


@pytest.mark.parametrize("cls", CONFIGS)
def test_help_documents_every_option(cls):
    text = " ".join(_parser(cls).format_help().split())
    for f in _leaf_fields(cls):
        help_ = f.metadata.get("help", "")
        assert help_, f"{cls.__name__}.{f.name} has no help text"
        assert "--" + f.name.replace("_", "-") in text
        assert " ".join(help_.split())[:40] in text


@pytest.mark.parametrize("cls", CONFIGS)
def test_defaults_are_valid_and_flags_parse(cls):
    cfg = dataclass_from_args(cls, _parser(cls).parse_args(["--robot", "arm1", "--mode", "client",
                                                            "--connect", "tcp/10.0.0.2:7447"]))
    assert cfg.robot == "arm1"
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ("tcp/10.0.0.2:7447",)
    cls().validate()


def test_sim_defaults_follow_the_issue():
    cfg = SimConfig()
    assert cfg.chunk_size_threshold == 0.5 and cfg.aggregation == "latest_only"
    assert cfg.episode_seeds() == (0, 1, 2)
    assert dataclasses.replace(cfg, seeds=(5, 9)).episode_seeds() == (5, 9)


def test_yaml_file_for_a_daemon(tmp_path):
    f = tmp_path / "server.yaml"
    f.write_text("robot: arm2\ncodec: jpeg\ncodec_options: {quality: 80}\n"
                 "zenoh:\n  mode: client\n  connect: [tcp/10.0.0.2:7447]\n")
    cfg = dataclass_from_args(ServerConfig, _parser(ServerConfig).parse_args(
        ["--config", str(f), "--codec-options", "quality=30"]))
    assert cfg.robot == "arm2" and cfg.codec == "jpeg" and cfg.codec_options == {"quality": 30}
    assert cfg.zenoh.connect == ("tcp/10.0.0.2:7447",)


@pytest.mark.parametrize("cls,changes,match", [
    (EdgeConfig, {"robot": "a/b"}, "robot 'a/b'"),
    (EdgeConfig, {"cameras": ()}, "at least one camera"),
    (EdgeConfig, {"cameras": ("a", "b", "a")}, r"\['a'\] listed more than once"),
    (EdgeConfig, {"image_height": 0}, "image_height=0"),
    (EdgeConfig, {"source": "webcam"}, "source='webcam'"),
    (EdgeConfig, {"source": "opencv", "opencv_sources": ("0",)}, "one opencv_sources entry"),
    (EdgeConfig, {"codec": ""}, "codec=''"),
    (EdgeConfig, {"codec": "jp/eg"}, "codec='jp/eg'"),
    (EdgeConfig, {"threads": 0}, "threads=0"),
    (EdgeConfig, {"telemetry_period_s": 0.0}, "telemetry_period_s=0.0"),
    (EdgeConfig, {"state_source": "robot"}, "state_source='robot'"),
    (EdgeConfig, {"state_source": "none"}, "needs source=opencv"),
    (EdgeConfig, {"capture_fps": 0.0}, "capture_fps=0.0"),
    (EdgeConfig, {"max_pending_s": float("inf")}, "max_pending_s=inf"),
    (ServerConfig, {"max_obs_age_s": -1.0}, "max_obs_age_s=-1.0"),
    (ServerConfig, {"refresh_interval_s": 0.0}, "refresh_interval_s=0.0"),
    (ServerConfig, {"mismatch_log_every": 0}, "mismatch_log_every=0"),
    (ServerConfig, {"rerun": "out.txt"}, "rerun='out.txt'"),
    (SimConfig, {"chunk_size_threshold": 1.5}, "chunk_size_threshold=1.5"),
    (SimConfig, {"aggregation": "median"}, "aggregation='median'"),
    (SimConfig, {"run_mode": "fast"}, "run_mode='fast'"),
    (SimConfig, {"episodes": 0}, "episodes=0"),
    (SimConfig, {"seeds": (1, -2)}, "seeds="),
    (SimConfig, {"horizon": -1}, "horizon=-1"),
    (SimConfig, {"obs_timeout_s": 0.0}, "obs_timeout_s=0.0"),
    (SimConfig, {"wait_for": ("se rver",)}, "wait_for role"),
    (SimConfig, {"control_freq": float("nan")}, "control_freq=nan"),
    (SimConfig, {"task": "Lift; rm -rf"}, "task="),
    (SimConfig, {"zenoh": ZenohConfig(connect=("localhost:7447",))}, "'localhost:7447'"),
    (SimConfig, {"zenoh": ZenohConfig(mode="mesh")}, "'mesh'"),
])
def test_validate_names_the_bad_value(cls, changes, match):
    with pytest.raises(ConfigError, match=match):
        dataclasses.replace(cls(), **changes).validate()


def test_choices_are_checked_in_files_too(tmp_path):
    f = tmp_path / "sim.toml"
    f.write_text('aggregation = "median"\n')
    with pytest.raises(ConfigError, match="'median' is not one of"):
        dataclass_from_args(SimConfig, _parser(SimConfig).parse_args(["--config", str(f)]))


def test_server_id_defaults_to_host_and_pid():
    assert ServerConfig().resolved_server_id().endswith(f"-{__import__('os').getpid()}")
    assert ServerConfig(server_id="gpu7").resolved_server_id() == "gpu7"
