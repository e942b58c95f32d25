"""Fast DDS XML profiles of the package, each written once to a file of the temporary folder.

- `COLLISION_WRITER_PROFILE` (the pose node's own, `use_node_profile`): the /collision_object writer sends
  its heartbeat every 50 ms instead of Fast DDS's 3 s. A reliable reader acknowledges a sample when a
  heartbeat asks, so without it the REMOVEs the node publishes as it stops are acknowledged 0-3 s later
  (2-2.5 s measured here), past the 2 s a stop may take; with it, in about 60 ms. Only that topic's writer
  is touched: a non-default profile whose name is the topic's, which rmw_fastrtps applies to it, beneath
  the QoS the node sets.
- `LOCAL_TRANSPORT_PROFILE` (the client's processes, see megapose_ros.client): shared-memory transport with
  16 MiB segments beside UDP on 127.0.0.1, as the default participant profile, and the writer profile above.

A profile of the user's (FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE, or a
DEFAULT_FASTRTPS_PROFILES.xml in the working folder) always wins: none of these is then used.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import MutableMapping

PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
COLLISION_HEARTBEAT_NS = 50_000_000

_HEADER = '<?xml version="1.0" encoding="UTF-8"?>\n'
_COLLISION_WRITER = f"""  <data_writer profile_name="/collision_object">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{COLLISION_HEARTBEAT_NS}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
"""
COLLISION_WRITER_PROFILE = (_HEADER + "<!-- megapose_ros pose node: prompt acknowledgements of /collision_object "
                            "(see megapose_ros/fastdds_profiles.py) -->\n"
                            '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
                            + _COLLISION_WRITER + "</profiles>\n")
LOCAL_TRANSPORT_PROFILE = _HEADER + """<!-- megapose_ros: large messages between processes of one host (see megapose_ros/client.py) -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>megapose_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>megapose_udp_loopback</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="megapose_local_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>megapose_shm</transport_id>
        <transport_id>megapose_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
""" + _COLLISION_WRITER + "</profiles>\n"


def profile_path(text: str) -> Path:
    """`text` written to megapose_ros_fastdds_<uid>_<digest>.xml of the temporary folder (once per content,
    atomically); its path."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"megapose_ros_fastdds_{os.getuid()}_{digest}.xml"
    if not path.is_file() or path.read_text() != text:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


def profile_chosen_elsewhere(env: MutableMapping[str, str]) -> bool:
    """True when Fast DDS is not the middleware or the user has a profile of their own."""
    if env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return True
    return any(env.get(v) for v in PROFILE_VARS) or Path("DEFAULT_FASTRTPS_PROFILES.xml").is_file()


def use_profile(env: MutableMapping[str, str], text: str) -> bool:
    """Point `env` at the profile `text` unless `profile_chosen_elsewhere`; True if it did."""
    if profile_chosen_elsewhere(env):
        return False
    try:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile_path(text))
    except OSError:   # no writable temporary folder: Fast DDS's defaults
        return False
    return True


def use_node_profile(env: MutableMapping[str, str] | None = None) -> bool:
    """Before rclpy.init of the pose node: `COLLISION_WRITER_PROFILE` for this process (see the module
    docstring); True if it is used."""
    return use_profile(os.environ if env is None else env, COLLISION_WRITER_PROFILE)
