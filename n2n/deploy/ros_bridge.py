"""The connection to a robot's rosbridge_server, with roslibpy: subscribe, publish, reconnect.

roslibpy runs the WebSocket on its own thread (its asyncio transport: an event loop that can be
stopped and started again in one process, unlike Twisted's reactor). The callbacks it calls only
hand each message to ``on_message``; nothing here waits on the network for the control loop,
except ``connect`` at start. A lost connection is retried with exponential backoff (roslibpy's
factory: ``reconnect_initial_s``, times 2.7 each try, at most ``reconnect_max_s``); the
subscriptions are queued again when the link drops and go out as soon as it is back, and a
publisher advertises again before its first message on the new link.

A message published while the link is down would be queued by roslibpy and sent on reconnect,
late: ``publish`` drops it instead, and the node's first message after a reconnect is a zero Twist.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import urlparse

from n2n.errors import UserError

LOG = logging.getLogger("n2n.ros")
TRANSPORT = "asyncio"


def require_roslibpy() -> None:
    try:
        import roslibpy  # noqa: F401
    except ImportError:
        raise UserError("n2n deploy ros needs roslibpy: pip install 'n2n[ros]'") from None


def check_url(url: str) -> str:
    try:
        u = urlparse(url) if isinstance(url, str) else None
        port = u.port if u is not None else None
    except ValueError:   # a port that is no number
        u, port = None, None
    if u is None or u.scheme not in ("ws", "wss") or not u.hostname or port is None:
        raise UserError(f"--url {url!r}: give the rosbridge WebSocket as ws://HOST:PORT (rosbridge_server's "
                        f"default port is 9090), e.g. ws://192.168.1.10:9090")
    return url


@dataclass(frozen=True)
class TopicSpec:
    name: str
    msgtype: str            # pkg/Name, as rosbridge takes on ROS 1 and ROS 2
    queue_length: int = 1   # the bridge keeps only the newest message for a slow client


class BridgeLink:
    """One rosbridge connection: ``subscribe`` topics whose messages go to ``on_message(topic,
    msg)``, ``publish`` to advertised topics, ``connected`` and counts of (re)connections."""

    def __init__(self, url: str, *, connect_timeout_s: float = 5.0, reconnect_initial_s: float = 0.5,
                 reconnect_max_s: float = 5.0, ping_s: float = 1.0):
        self.url = check_url(url)
        self.connect_timeout_s = connect_timeout_s
        self.ping_s = ping_s
        self.reconnect = (reconnect_initial_s, reconnect_max_s)
        self.ros: Any = None
        self._topics: dict[str, Any] = {}
        self._subs: dict[str, tuple[TopicSpec, Callable[[str, dict[str, Any]], None]]] = {}
        self._ready = threading.Event()
        self._gone = threading.Event()
        self.connections = 0      # successful connections, the first included
        self.disconnects = 0
        self.on_connect: Callable[[], None] = lambda: None
        self.on_disconnect: Callable[[], None] = lambda: None

    # ------------------------------------------------------------------ life cycle
    def connect(self) -> None:
        """Connect, or one line with the URL and what to check (exit 2)."""
        require_roslibpy()
        import roslibpy
        from roslibpy.comm import select_factory

        factory = select_factory(TRANSPORT)
        factory.set_initial_delay(self.reconnect[0])
        factory.set_max_delay(self.reconnect[1])
        # A link that goes silent without closing (a loose cable, a dead Wi-Fi) would be noticed
        # only when TCP gives up, minutes later: WebSocket pings notice it in 2 x ping_s, and the
        # factory reconnects. Set on the protocol class, which autobahn reads before the factory's
        # defaults (its per-protocol configuration), so the first connection has them too.
        factory.protocol.autoPingInterval = self.ping_s
        factory.protocol.autoPingTimeout = 2.0 * self.ping_s
        self.ros = roslibpy.Ros(self.url, transport=TRANSPORT)
        self.ros.on("ready", self._connected)
        self.ros.on("close", self._closed)
        try:
            self.ros.run(timeout=self.connect_timeout_s)
        except Exception:   # roslibpy's RosTimeoutError, or a refused socket
            self.close()
            host = urlparse(self.url)
            raise UserError(
                f"cannot reach rosbridge at {self.url} within {self.connect_timeout_s:g} s: check that "
                f"rosbridge_server runs on the robot (ROS 2: ros2 launch rosbridge_server "
                f"rosbridge_websocket_launch.xml; ROS 1: roslaunch rosbridge_server rosbridge_websocket.launch), "
                f"that {host.hostname} is the robot's address and port {host.port} its rosbridge port, and that "
                f"no firewall blocks TCP {host.port}") from None
        if not self.connections:   # the ready event came before our listener: count it here
            self._connected()

    def _connected(self, *_: Any) -> None:
        if self._ready.is_set():
            return
        self._gone.clear()
        self._ready.set()
        self.connections += 1
        if self.connections > 1:
            LOG.warning("rosbridge %s: reconnected", self.url)
        self.on_connect()

    def _closed(self, *_: Any) -> None:
        self._gone.set()
        if not self._ready.is_set():
            return
        self._ready.clear()
        if self.ros is None:   # our own close()
            return
        self.disconnects += 1
        for spec, on_message in self._subs.values():   # sent as soon as the next connection is ready
            self.ros.off(spec.name)
            self._subscribe(spec, on_message)
        LOG.warning("rosbridge %s: connection lost; retrying with backoff (at most every %g s)",
                    self.url, self.reconnect[1])
        self.on_disconnect()

    @property
    def connected(self) -> bool:
        return self._ready.is_set() and self.ros is not None and bool(self.ros.is_connected)

    def close(self) -> None:
        """Unadvertise, close the socket and stop roslibpy's loop (after the messages sent before)."""
        if self.ros is None:
            return
        ros, self.ros = self.ros, None
        try:
            if self._ready.is_set():
                for topic in self._topics.values():
                    topic.unadvertise() if topic.is_advertised else topic.unsubscribe()
                ros.close()
                self._gone.wait(1.0)   # the server's answer to the close handshake, so neither side waits
            ros.factory.manager.terminate()
        except Exception as exc:   # shutting down: a socket already gone is no news
            LOG.debug("closing rosbridge: %s", exc)

    # ------------------------------------------------------------------ topics
    def subscribe(self, spec: TopicSpec, on_message: Callable[[str, dict[str, Any]], None]) -> None:
        self._subs[spec.name] = (spec, on_message)
        self._subscribe(spec, on_message)

    def _subscribe(self, spec: TopicSpec, on_message: Callable[[str, dict[str, Any]], None]) -> None:
        import roslibpy

        # reconnect_on_close=False: roslibpy would re-send a subscription a second after the link
        # drops, which can come after the reconnect; _closed queues it for the next connection
        topic = roslibpy.Topic(self.ros, spec.name, spec.msgtype, queue_length=spec.queue_length,
                               reconnect_on_close=False)
        topic.subscribe(lambda msg, name=spec.name: on_message(name, msg))
        self._topics["sub:" + spec.name] = topic

    def advertise(self, spec: TopicSpec) -> None:
        import roslibpy

        # without reconnect_on_close a lost link forgets the advertisement, and the first publish
        # on the next connection advertises again before it sends (roslibpy's Topic.publish)
        topic = roslibpy.Topic(self.ros, spec.name, spec.msgtype, queue_size=1, reconnect_on_close=False)
        topic.advertise()
        self._topics["pub:" + spec.name] = topic

    def publish(self, name: str, msg: dict[str, Any]) -> bool:
        """Send now or drop (False): never queued for a later connection."""
        import roslibpy

        if not self.connected:
            return False
        self._topics["pub:" + name].publish(roslibpy.Message(msg))
        return True

    def topic_type(self, name: str, timeout_s: float = 2.0) -> str | None:
        """The topic's type as the robot's rosapi reports it ('' for a topic nobody publishes yet);
        None when rosapi does not answer (then the types are not checked)."""
        import roslibpy

        try:
            out = roslibpy.Service(self.ros, "/rosapi/topic_type", "rosapi/TopicType").call(
                roslibpy.ServiceRequest({"topic": name}), timeout=timeout_s)
        except Exception as exc:   # no rosapi node, or it timed out
            LOG.warning("rosapi did not answer for %s (%s): topic types not checked", name, exc)
            return None
        return str(out.get("type", ""))
