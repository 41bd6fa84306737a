"""The shipped Fast DDS profile: what it declares, and that Fast DDS loads it and moves large
images with it between processes.

How many best-effort images it saves from loss is a measurement, not a test: `stereonet_bench dds`.
"""

import pathlib
from xml.etree import ElementTree

from stereonet_ros.pipeline.resources import fastdds_profile
from stereonet_ros.tools.bench.dds import deliver

REPO = pathlib.Path(__file__).resolve().parents[2]
NAMESPACE = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_profile_declares_a_16_mib_shared_memory_segment_by_default():
    assert fastdds_profile().name == "fastdds_large_shm.xml"  # installed or in the checkout
    root = ElementTree.parse(REPO / "config" / "fastdds_large_shm.xml").getroot()
    segments = [int(d.findtext("p:segment_size", namespaces=NAMESPACE))
                for d in root.iterfind(".//p:transport_descriptor", NAMESPACE)
                if d.findtext("p:type", namespaces=NAMESPACE) == "SHM"]
    assert segments == [16 * 2 ** 20]
    participant = root.find(".//p:participant", NAMESPACE)
    assert participant.get("is_default_profile") == "true"
    assert participant.findtext(".//p:useBuiltinTransports", namespaces=NAMESPACE) == "false"


def test_fast_dds_loads_the_profile_and_delivers_large_images():
    """Reliable 3.7 MB images (1280x720 32FC1) arrive, every one, with the profile: Fast DDS
    accepted it and its transports carry such images."""
    received = deliver(1280, 720, 5, 5.0, profile=str(fastdds_profile()), reliable=True)
    assert received == 5
