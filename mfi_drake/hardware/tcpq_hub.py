"""A loopback hub for LCM's ``tcpq`` transport: LCM traffic between processes without multicast.

Each process is a client (``DrakeLcm("tcpq://127.0.0.1:P")``) of this server, which relays
every ``PUBLISH`` to the clients whose subscription matches the channel, through a queue and a
sender thread per client. It binds only to a loopback address. The protocol, the queues, the
latency and the linger: docs/design/hardware.md.
"""

from __future__ import annotations

import ipaddress
import queue
import re
import socket
import struct
import threading
from urllib.parse import urlparse

MAGIC_SERVER = 0x287617FA
MAGIC_CLIENT = 0x287617FB
PROTOCOL_VERSION = 0x0100
PUBLISH, SUBSCRIBE, UNSUBSCRIBE = 1, 2, 3
_WORD = struct.Struct(">I")


def loopback_address(url: str) -> tuple[str, int]:
    """(host, port) of a ``tcpq://HOST:PORT`` URL; ValueError unless HOST is in 127.0.0.0/8."""
    parsed = urlparse(url)
    if parsed.scheme != "tcpq":
        raise ValueError(f"not a tcpq:// URL: {url!r}")
    host, port = parsed.hostname or "127.0.0.1", parsed.port or 7700
    if ipaddress.ip_address(host) not in ipaddress.ip_network("127.0.0.0/8"):
        raise ValueError(f"the tcpq hub binds only to a loopback address (got {host!r})")
    return host, port


class _Client:
    """One connected client: its subscriptions and an outbound queue drained by its own
    sender thread, so that a client that is not reading never blocks the others."""

    def __init__(self, connection: socket.socket, queue_size: int):
        self.connection = connection
        self.patterns: dict[str, re.Pattern] = {}
        self.outbox: queue.Queue = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.sender = threading.Thread(target=self._send_loop, name="tcpq-hub-sender",
                                       daemon=True)
        self.sender.start()

    def wants(self, channel: str) -> bool:
        return any(p.fullmatch(channel) for p in list(self.patterns.values()))

    def enqueue(self, frame: bytes) -> bool:
        try:
            self.outbox.put_nowait(frame)
            return True
        except queue.Full:
            self.dropped += 1  # like a full UDP socket buffer: the newest message is lost
            return False

    def close(self) -> None:
        try:
            self.outbox.put_nowait(None)
        except queue.Full:
            pass

    def _send_loop(self) -> None:
        while True:
            frame = self.outbox.get()
            if frame is None:
                return
            try:
                self.connection.sendall(frame)
            except OSError:
                return


class TcpqHub:
    """The tcpq relay server on ``host:port`` (loopback only); ``start()`` runs it in threads.

    ``messages_relayed`` counts forwarded deliveries (one message to two subscribers is two).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 7700, queue_size: int = 2000):
        loopback_address(f"tcpq://{host}:{port}")  # refuses a non-loopback host
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind((host, port))
        self._server.listen(16)
        self.address = self._server.getsockname()
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._queue_size = queue_size
        self.messages_relayed = 0
        self._threads: list[threading.Thread] = []

    def client_count(self) -> int:
        """How many clients are connected now."""
        with self._lock:
            return len(self._clients)

    @property
    def url(self) -> str:
        return f"tcpq://{self.address[0]}:{self.address[1]}"

    def start(self) -> TcpqHub:
        thread = threading.Thread(target=self._accept_loop, name="tcpq-hub", daemon=True)
        thread.start()
        self._threads.append(thread)
        return self

    def stop(self) -> None:
        self._stopping.set()
        try:
            self._server.close()
        except OSError:
            pass
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            try:
                client.connection.shutdown(socket.SHUT_RDWR)
                client.connection.close()
            except OSError:
                pass

    def __enter__(self) -> TcpqHub:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                connection, _ = self._server.accept()
            except OSError:
                return
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._serve, args=(connection,),
                                      name="tcpq-hub-client", daemon=True)
            thread.start()
            self._threads.append(thread)

    def _serve(self, connection: socket.socket) -> None:
        client = None
        try:
            magic, _version = _read_word(connection), _read_word(connection)
            if magic != MAGIC_CLIENT:
                return
            connection.sendall(_WORD.pack(MAGIC_SERVER) + _WORD.pack(PROTOCOL_VERSION))
            client = _Client(connection, self._queue_size)
            with self._lock:
                self._clients.append(client)
            while not self._stopping.is_set():
                kind = _read_word(connection)
                channel = _read_exact(connection, _read_word(connection)).decode()
                if kind == SUBSCRIBE:
                    client.patterns[channel] = re.compile(channel)
                elif kind == UNSUBSCRIBE:
                    client.patterns.pop(channel, None)
                elif kind == PUBLISH:
                    data = _read_exact(connection, _read_word(connection))
                    self._relay(channel, data)
                else:
                    return  # a protocol error: drop this client
        except (OSError, ConnectionError):
            return
        finally:
            if client is not None:
                with self._lock:
                    self._clients.remove(client)
                client.close()
            try:
                connection.close()
            except OSError:
                pass

    def _relay(self, channel: str, data: bytes) -> None:
        name = channel.encode()
        frame = b"".join((_WORD.pack(PUBLISH), _WORD.pack(len(name)), name,
                          _WORD.pack(len(data)), data))
        with self._lock:
            targets = [c for c in self._clients if c.wants(channel)]
        for client in targets:
            if client.enqueue(frame):
                self.messages_relayed += 1


def _read_exact(connection: socket.socket, size: int) -> bytes:
    chunks, remaining = [], size
    while remaining > 0:
        chunk = connection.recv(remaining)
        if not chunk:
            raise ConnectionError("client closed")
        _quickack(connection)
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def _read_word(connection: socket.socket) -> int:
    return _WORD.unpack(_read_exact(connection, 4))[0]


def _quickack(connection: socket.socket) -> None:
    """Acknowledge now (Linux; re-armed after every read): the client's Nagle waits on it."""
    option = getattr(socket, "TCP_QUICKACK", None)
    if option is not None:
        try:
            connection.setsockopt(socket.IPPROTO_TCP, option, 1)
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    """``python -m mfi_drake.hardware.tcpq_hub [--port P] [--linger S]``: serve until
    interrupted (Ctrl-C or SIGTERM), then relay on while clients remain, for at most S s (a
    vanished hub aborts LCM's tcpq client before it can stop on a stale status)."""
    import argparse
    import signal
    import time

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=7700)
    parser.add_argument("--linger", type=float, default=0.0,
                        help="s to keep relaying after a stop request while clients remain")
    args = parser.parse_args(argv)
    hub = TcpqHub(args.host, args.port).start()
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    print(f"serving {hub.url} (Ctrl-C to stop)", flush=True)
    try:
        while not stopping.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    deadline = time.monotonic() + max(args.linger, 0.0)
    while hub.client_count() > 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    hub.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
