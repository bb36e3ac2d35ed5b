"""LCM's tcpq transport through our loopback hub (mfi_drake.hardware.tcpq_hub): two
DrakeLcm clients exchange messages on 127.0.0.1 without multicast."""

import socket
import subprocess
import sys
import time

import pytest
from drake import lcmt_panda_status
from pydrake.lcm import DrakeLcm

from mfi_drake.hardware.run import start_hub_if_tcpq
from mfi_drake.hardware.tcpq_hub import TcpqHub, loopback_address


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def hub_url():
    url = f"tcpq://127.0.0.1:{free_port()}"
    hub = start_hub_if_tcpq(url)
    yield url
    hub.terminate()
    hub.wait(timeout=5)


def pump(lcm, until, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline:
        lcm.HandleSubscriptions(10)


def test_two_clients_exchange_messages_through_the_loopback_hub(hub_url):
    publisher, subscriber = DrakeLcm(hub_url), DrakeLcm(hub_url)
    got, other = [], []
    subscriber.Subscribe("PANDA_STATUS", lambda data: got.append(lcmt_panda_status.decode(data)))
    subscriber.Subscribe("OTHER", lambda data: other.append(data))
    time.sleep(0.2)  # the subscriptions reach the hub
    for k in range(20):
        message = lcmt_panda_status()
        message.utime = k
        publisher.Publish("PANDA_STATUS", message.encode())
    pump(subscriber, lambda: len(got) == 20)
    assert [m.utime for m in got] == list(range(20))  # all, in order
    assert other == []  # only the subscribed channel is relayed


def test_regex_subscription_sees_every_channel(hub_url):
    publisher, logger = DrakeLcm(hub_url), DrakeLcm(hub_url)
    seen = []
    logger.SubscribeAllChannels(lambda channel, data: seen.append(channel))
    time.sleep(0.2)
    for channel in ("PANDA_STATUS", "PANDA_COMMAND", "FT_SENSOR"):
        publisher.Publish(channel, b"x")
    pump(logger, lambda: len(seen) == 3)
    assert sorted(seen) == ["FT_SENSOR", "PANDA_COMMAND", "PANDA_STATUS"]


def test_hub_refuses_a_non_loopback_address():
    with pytest.raises(ValueError, match="loopback"):
        loopback_address("tcpq://10.0.0.1:7700")
    with pytest.raises(ValueError, match="loopback"):
        TcpqHub("0.0.0.0", 0)
    assert loopback_address("tcpq://127.0.0.1:7701") == ("127.0.0.1", 7701)


def test_hub_script_serves_until_stopped():
    port = free_port()
    hub = subprocess.Popen([sys.executable, "-m", "mfi_drake.hardware.tcpq_hub", "--port",
                            str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert hub.stdout.readline().startswith(f"serving tcpq://127.0.0.1:{port}")
    finally:
        hub.terminate()
        hub.wait(timeout=5)


CLIENT_OUTLIVES_HUB = """
import sys, time
from pydrake.lcm import DrakeLcm
lcm = DrakeLcm(sys.argv[1])
got = []
lcm.Subscribe("X", got.append)
lcm.Publish("X", b"x")
deadline = time.monotonic() + 10
while not got and time.monotonic() < deadline:
    lcm.HandleSubscriptions(10)
print("connected", flush=True)
sys.stdin.readline()                 # the test has asked the hub to stop
for _ in range(20):                  # a stale bus, pumped as the controller pumps it
    lcm.HandleSubscriptions(10)
print("survived", flush=True)
"""


@pytest.mark.parametrize("linger", [0.0, 30.0])
def test_a_lingering_hub_outlives_its_clients_and_then_exits(linger):
    """Once asked to stop, the hub with a linger relays on until its last client leaves
    (then exits at once); without one it exits at once, and LCM's tcpq client then aborts
    its process (SIGABRT) in the next HandleSubscriptions: why sim-driver's hub lingers."""
    port = free_port()
    url = f"tcpq://127.0.0.1:{port}"
    hub = subprocess.Popen([sys.executable, "-m", "mfi_drake.hardware.tcpq_hub", "--port",
                            str(port), "--linger", str(linger)], stdout=subprocess.PIPE,
                           text=True)
    client = None
    try:
        assert hub.stdout.readline().startswith("serving")
        client = subprocess.Popen([sys.executable, "-c", CLIENT_OUTLIVES_HUB, url],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        assert client.stdout.readline().strip() == "connected"
        hub.terminate()
        time.sleep(0.5)
        assert (hub.poll() is None) == (linger > 0)  # lingering while the client is there
        out, _ = client.communicate("go\n", timeout=30)
        if linger > 0:
            assert client.returncode == 0 and "survived" in out
            hub.wait(timeout=5)                        # the client left: the hub ends
        else:
            assert client.returncode == -6 and "survived" not in out  # SIGABRT in LCM
    finally:
        for process in (client, hub):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(timeout=5)
