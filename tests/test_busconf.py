"""The bus configuration loader: one precedence order, defaults, SPEC syntax, one error per bad value."""

from __future__ import annotations

import json

import pytest
from harness import canloop

from canloop.busconf.config import (
    BUS_TOML_PATH,
    UDP_DEFAULT_GROUP_IPV6,
    load_bus_config,
    parse_bus_spec,
)
from canloop.errors import InputError


@pytest.fixture()
def no_vcan(tmp_path):
    net = tmp_path / "net"
    net.mkdir()
    (net / "lo").mkdir()
    return net


@pytest.fixture()
def with_vcan(tmp_path):
    net = tmp_path / "net_vcan"
    (net / "vcan0").mkdir(parents=True)
    return net


def _toml(tmp_path, text, name="bus.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_python_cans_default_group_is_ours():
    from can.interfaces.udp_multicast import UdpMulticastBus

    assert UDP_DEFAULT_GROUP_IPV6 == UdpMulticastBus.DEFAULT_GROUP_IPv6


def test_default_without_vcan_is_host_local_udp_multicast(no_vcan):
    cfg = load_bus_config(environ={}, net_dir=no_vcan)
    assert (cfg.interface, cfg.channel) == ("udp_multicast", UDP_DEFAULT_GROUP_IPV6)
    assert cfg.options == {"port": 43113, "hop_limit": 0}
    assert cfg.bitrate == 500_000
    assert cfg.source["interface"].startswith("default")
    assert cfg.source["bitrate"] == f"{BUS_TOML_PATH} [bus] bitrate"


def test_default_with_vcan0_is_socketcan(with_vcan):
    cfg = load_bus_config(environ={}, net_dir=with_vcan)
    assert (cfg.interface, cfg.channel, cfg.options) == ("socketcan", "vcan0", {})


def test_precedence_flags_env_file_default(tmp_path, no_vcan):
    path = _toml(tmp_path, """
[bus]
interface = "virtual"
bitrate = 250000
[interface.virtual]
channel = "from_file"
[interface.udp_multicast]
port = 40001
""")
    # file only
    cfg = load_bus_config(environ={}, config_path=path, net_dir=no_vcan)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "from_file", 250_000)
    assert cfg.source["channel"] == f"{path} [interface.virtual] channel"
    # environment beats the file, key by key; CAN_INTERFACE beats CAN_CONFIG's interface
    env = {"CAN_CONFIG": json.dumps({"interface": "socketcan", "channel": "239.1.2.3", "port": 40002}),
           "CAN_INTERFACE": "udp_multicast", "CAN_BITRATE": "125000"}
    cfg = load_bus_config(environ=env, config_path=path, net_dir=no_vcan)
    assert cfg.interface == "udp_multicast" and cfg.source["interface"] == "environment CAN_INTERFACE"
    assert cfg.bitrate == 125_000
    assert cfg.options["port"] == 40002 and cfg.source["options.port"] == "environment CAN_CONFIG['port']"
    assert cfg.channel == "239.1.2.3" and cfg.source["channel"] == "environment CAN_CONFIG['channel']"
    # flags beat the environment
    cfg = load_bus_config("udp_multicast:239.74.163.2,port=40003", 1_000_000, environ=env, config_path=path,
                          net_dir=no_vcan)
    assert (cfg.interface, cfg.channel, cfg.options["port"], cfg.bitrate) == \
        ("udp_multicast", "239.74.163.2", 40003, 1_000_000)
    assert cfg.source["bitrate"] == "--bitrate 1000000"
    # a per-interface table applies to the interface chosen, wherever the choice came from
    cfg = load_bus_config("udp_multicast", environ={}, config_path=path, net_dir=no_vcan)
    assert cfg.options["port"] == 40001 and cfg.channel == UDP_DEFAULT_GROUP_IPV6


def test_can_config_channel_is_validated(tmp_path, no_vcan):
    env = {"CAN_CONFIG": json.dumps({"channel": "cfgchan"}), "CAN_INTERFACE": "udp_multicast"}
    with pytest.raises(InputError, match=r"environment CAN_CONFIG\['channel'\] = 'cfgchan': udp_multicast needs"):
        load_bus_config(environ=env, net_dir=no_vcan)


def test_environment_read_like_python_can(monkeypatch, no_vcan):
    import can.util

    env = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "envchan", "CAN_BITRATE": "250000",
           "CAN_CONFIG": json.dumps({"channel": "ignored", "receive_buffer": 5})}
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    theirs = can.util.load_environment_config()
    ours = load_bus_config(net_dir=no_vcan)
    assert ours.interface == theirs["interface"] and ours.channel == theirs["channel"]
    assert ours.bitrate == int(theirs["bitrate"]) and ours.options["receive_buffer"] == theirs["receive_buffer"]


@pytest.mark.parametrize("spec, expected", [
    ("auto", (None, None, {})),
    ("udp_multicast", ("udp_multicast", None, {})),
    ("socketcan:vcan0", ("socketcan", "vcan0", {})),
    ("virtual:loop1", ("virtual", "loop1", {})),
    ("udp_multicast:ff15::1,port=43114", ("udp_multicast", "ff15::1", {"port": 43114})),
    ("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", ("udp_multicast", UDP_DEFAULT_GROUP_IPV6, {})),
    ("virtual:x,flag=true,name=abc", ("virtual", "x", {"flag": True, "name": "abc"})),
    # python-can's -i/-c order, as the issue writes it: canloop replay --to-bus socketcan,vcan0
    ("socketcan,vcan0", ("socketcan", "vcan0", {})),
    ("udp_multicast,ff15::1,port=43114", ("udp_multicast", "ff15::1", {"port": 43114})),
])
def test_spec_syntax(spec, expected):
    assert parse_bus_spec(spec) == expected


@pytest.mark.parametrize("spec", ["", "socketcan:", ":vcan0", "virtual:x,noequals", "auto:vcan0", "auto,vcan0",
                                  "virtual,=1"])
def test_bad_spec_names_the_flag(spec):
    with pytest.raises(InputError, match=r"--bus"):
        parse_bus_spec(spec)


def test_spec_round_trip(no_vcan):
    for spec in ("udp_multicast:239.74.163.2,port=40100", "virtual:abc", "socketcan:can1"):
        cfg = load_bus_config(spec, environ={}, net_dir=no_vcan)
        again = load_bus_config(cfg.spec(), environ={}, net_dir=no_vcan)
        assert (again.interface, again.channel, again.options) == (cfg.interface, cfg.channel, cfg.options)


def test_hop_limit_other_than_zero_is_refused_naming_where(tmp_path, no_vcan):
    path = _toml(tmp_path, "[interface.udp_multicast]\nhop_limit = 1\n")
    with pytest.raises(InputError, match=r"bus\.toml \[interface\.udp_multicast\] hop_limit = 1: .*hop_limit 0"):
        load_bus_config("udp_multicast", environ={}, config_path=path, net_dir=no_vcan)
    with pytest.raises(InputError, match=r"environment CAN_CONFIG\['hop_limit'\]"):
        load_bus_config("udp_multicast", environ={"CAN_CONFIG": '{"hop_limit": 2}'}, net_dir=no_vcan)
    with pytest.raises(InputError, match=r"--bus 'udp_multicast,hop_limit=1'"):
        load_bus_config("udp_multicast,hop_limit=1", environ={}, net_dir=no_vcan)


@pytest.mark.parametrize("text, where", [
    ("[bus]\nbitrate = 2000000\n", r"\[bus\] bitrate = 2000000: .*5000\.\.1000000"),
    ("[bus]\nbitrate = \"fast\"\n", r"\[bus\] bitrate = 'fast'"),
    ("[bus]\nspeed = 1\n", r"\[bus\] unknown key 'speed'"),
    ("[bus]\nchannel = \"vcan0\"\n", r"\[bus\] channel: put the channel under \[interface.NAME\]"),
    ("[buss]\n", r"unknown table \[buss\]"),
    ("[bus]\ninterface = \"nosuchbus\"\n", r"\[bus\] interface = 'nosuchbus': unknown python-can interface"),
    ("[bus\n", r"not valid TOML"),
    ("[bus]\ninterface = \"udp_multicast\"\n[interface.udp_multicast]\nport = 70000\n",
     r"\[interface\.udp_multicast\] port = 70000: the UDP port must be 1\.\.65535"),
    ("[bus]\ninterface = \"udp_multicast\"\n[interface.udp_multicast]\nchannel = \"10.0.0.1\"\n",
     r"channel = '10\.0\.0\.1': udp_multicast needs a multicast group"),
    ("[interface.virtual]\nreceive_own_messages = true\n[bus]\ninterface = \"virtual\"\n",
     r"\[interface\.virtual\] receive_own_messages: option 'receive_own_messages' is not accepted"),
])
def test_bad_file_values_name_file_and_key(tmp_path, no_vcan, text, where):
    path = _toml(tmp_path, text)
    with pytest.raises(InputError, match=where) as err:
        load_bus_config(environ={}, config_path=path, net_dir=no_vcan)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_bad_environment_values(no_vcan):
    with pytest.raises(InputError, match=r"environment CAN_CONFIG: not valid JSON"):
        load_bus_config(environ={"CAN_CONFIG": "{port: 1}"}, net_dir=no_vcan)
    with pytest.raises(InputError, match=r"environment CAN_CONFIG: must be a JSON object"):
        load_bus_config(environ={"CAN_CONFIG": "[1]"}, net_dir=no_vcan)
    with pytest.raises(InputError, match=r"environment CAN_BITRATE = '12x'"):
        load_bus_config(environ={"CAN_BITRATE": "12x"}, net_dir=no_vcan)
    with pytest.raises(InputError, match=r"--bitrate 0"):
        load_bus_config(bitrate=0, environ={}, net_dir=no_vcan)


def test_cli_bus_json_and_bad_input():
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["CAN_CHANNEL"] = "vbus7"
    done = canloop("bus", "--json", "--bus", "virtual", env=env, timeout=60)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert {"interface", "channel", "options", "bitrate", "source"} <= doc.keys()
    assert (doc["interface"], doc["channel"]) == ("virtual", "vbus7")
    assert doc["source"] == {"interface": "--bus 'virtual'", "channel": "environment CAN_CHANNEL",
                             "bitrate": f"{BUS_TOML_PATH} [bus] bitrate"}
    del env["CAN_CHANNEL"]
    bad = canloop("bus", "--bus", "udp_multicast,hop_limit=1", env=env, timeout=60)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.count("\n") == 1 and "hop_limit" in bad.stderr and "Traceback" not in bad.stderr
