"""`motpose_node` as a subprocess and an rclpy client beside it: the one harness that replay
(`--through-node`), the node benchmark (`bench_node`) and the tests start the node and talk to it with.

- `private_domain_id`: a DDS domain of this process's own (1..101 from the process id), used with
  localhost-only discovery.
- `node_command`: the `python -m motpose_ros.runtime.node --ros-args ...` command line.
- `NodeProcess`: the node started with it, its output in a log file, stopped with SIGINT (SIGKILL
  when it does not exit).
- `RosClient`: an rclpy context of its own on a given domain with one node and an executor spun by a
  background thread.
Every wait here is bounded.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from motpose_ros.offline.environment import node_process_env


def private_domain_id(pid: int | None = None) -> int:
    """A DDS domain in 1..101 derived from the process id (`pid`, default this process's).

    101 is the largest domain whose DDS ports stay below Linux's ephemeral range (32768-60999), the
    range ROS 2 calls safe ("About Domain ID"); in a higher domain a port another socket of the
    machine happens to hold can keep a participant from discovery.
    """
    return 1 + (os.getpid() if pid is None else pid) % 101


def param_text(value: Any) -> str:
    """A parameter value as the text of `-p name:=value`: booleans in lower case, lists in brackets,
    `''` for the empty string, anything else as `str`."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ",".join(param_text(v) for v in value) + "]"
    if isinstance(value, str) and value == "":
        return "''"
    return str(value)


def node_command(params: Mapping[str, Any] | None = None, params_file: str | Path | None = None,
                 remaps: Mapping[str, str] | None = None) -> list[str]:
    """`python -m motpose_ros.runtime.node --ros-args` with the parameters file, parameters and remappings."""
    args = [sys.executable, "-m", "motpose_ros.runtime.node", "--ros-args"]
    if params_file is not None:
        args += ["--params-file", str(params_file)]
    for name, value in (params or {}).items():
        args += ["-p", f"{name}:={param_text(value)}"]
    for src, dst in (remaps or {}).items():
        args += ["-r", f"{src}:={dst}"]
    return args


class NodeProcess:
    """`node_command(params, params_file, remaps)` in its own process with environment `env`
    (default `node_process_env()`: this process's DDS settings) in `cwd` (default this one's); its
    output goes to `log_path` (discarded without one)."""

    def __init__(self, params: Mapping[str, Any] | None = None, log_path: str | Path | None = None,
                 params_file: str | Path | None = None, remaps: Mapping[str, str] | None = None,
                 env: Mapping[str, str] | None = None, cwd: str | Path | None = None) -> None:
        self.log_path = Path(log_path) if log_path is not None else None
        self._log = self.log_path.open("w") if self.log_path is not None else subprocess.DEVNULL
        try:
            self.process = subprocess.Popen(node_command(params, params_file, remaps), cwd=cwd,
                                            env=dict(node_process_env() if env is None else env),
                                            stdout=self._log, stderr=subprocess.STDOUT)
        except BaseException:
            self._close_log()
            raise

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def log(self) -> str:
        """The node's output so far ('' without a log file or when it cannot be read)."""
        if self.log_path is None:
            return ""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, lines: int = 15) -> str:
        return "\n".join(self.log().splitlines()[-lines:])

    def wait_for_log(self, text: str, timeout: float, period: float = 0.02) -> bool:
        """Whether `text` appears in the log within `timeout` s (False at once when the node exits
        without it)."""
        deadline = time.monotonic() + timeout
        while text not in self.log():
            if not self.alive() or time.monotonic() >= deadline:
                return text in self.log()
            time.sleep(period)
        return True

    def wait_exit(self, timeout: float) -> int | None:
        """The exit code once the process has exited, None when it still runs after `timeout` s."""
        try:
            return self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def rss_mb(self) -> float:
        """Resident memory of the process in MiB (from /proc, 0.1 MiB steps), NaN when it is gone."""
        try:
            for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
        except OSError:
            pass
        return float("nan")

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGINT (a clean shutdown), then SIGKILL after `timeout` s; returns the exit code."""
        if self.alive():
            self.process.send_signal(signal.SIGINT)
            if self.wait_exit(timeout) is None:
                self.process.kill()
                self.wait_exit(5.0)
        self._close_log()
        return self.process.returncode

    def _close_log(self) -> None:
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class RosClient:
    """An rclpy context of its own on `domain_id` with the node `node_name` and an executor spun by
    a background thread. `spin_error` is the exception that stopped the spinning, None while it runs
    (or after a clean shutdown)."""

    def __init__(self, node_name: str, domain_id: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.domain_id = int(domain_id)
        self.spin_error: Exception | None = None
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        try:
            self.node = rclpy.create_node(node_name, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.shutdown()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{node_name}-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # kept for the waits that poll this client
                if not self._stop.is_set() and self.context.ok():
                    self.spin_error = exc
                return

    def create_node(self, name: str) -> Any:
        """Another node in this context, spun by the same executor."""
        import rclpy

        node = rclpy.create_node(name, context=self.context)
        self.executor.add_node(node)
        return node

    def shutdown(self) -> None:
        """Stop spinning, destroy every node and shut the context down."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        for node in list(self.executor.get_nodes()):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown(timeout_sec=2.0)
        if self.context.ok():
            self.context.shutdown()

    def __enter__(self) -> RosClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
