"""Runs the franky-sim MuJoCo FR3 headless on one loopback address for the Franka bridge tests.

Usage: franky_sim_server.py HOST [--accept-guiding]
  (e.g. 127.0.3.7; FCI on HOST:1337, the gripper beside it)
Prints "READY HOST" once the robot server listens, then serves at 1 kHz until killed.
A missing simulator exits with status 3 and "MISSING <reason>", so the test can say so.
"""

import sys

try:
    import franky_sim
    from franky_sim.mujoco_simulator import MujocoSimulator
except ImportError as e:  # the test turns this into a SKIPPED line, or a failure in CI
    print(f"MISSING {e}", flush=True)
    sys.exit(3)


def reply_connect_as_franka_rs_reads_it() -> None:
    """franky-sim 1.0.4 answers Connect with a 16-bit status and the version after it
    (`<HH4x`); franka-rs 0.3.0 reads a packed 8-bit status and the version right after it
    (`<BH`), so it would see version 0x0A00 and refuse. Which one the real FR3 sends is an
    open question (see schemas/franka.md); this test-only shim answers the way franka-rs
    reads, and changes nothing else in the simulator. The gripper (its own port, 16-bit
    command header) gets the same `<HH4x` from franky-sim, four bytes more than libfranka's
    gripper Connect response (a 16-bit status and the version, `<HH`), which franka-rs reads
    exactly; the shim sends that."""
    import struct
    from franky_sim import franka_server as fs

    def handle(self, server, command_type_struct="I"):
        if server.udp_connected:
            return
        # "H": the gripper's 16-bit command header; "I": the robot's.
        status = "<HH" if command_type_struct == "H" else "<BH"
        payload = struct.pack(status, fs.ConnectStatus.kSuccess.value, server.library_version)
        header = fs.MessageHeader(self.command_type, self.command_id, len(payload))
        self.client_socket.sendall(
            header.to_bytes(command_type_struct=command_type_struct) + payload
        )
        server._setup_udp_connection(self.network_udp_port)

    fs.ConnectCommand.handle = handle


def accept_guiding_mode() -> None:
    """franky-sim 1.0.4 has no SetGuidingMode (libfranka's command 6: six axis flags and a
    nullspace flag, one byte each) and drops the connection on it. With --accept-guiding this
    test-only shim answers it with success, as the FR3 does, and changes nothing else: the
    simulated arm keeps holding where it is (no hand moves it), and keeps sending its states.
    Only `dmdflow franka --guiding`'s own path (connect, guiding mode, read, publish) is
    exercised by it; what a hand would do is not simulated."""
    import struct
    from dataclasses import dataclass
    from franky_sim import franka_robot_server as frs
    from franky_sim.franka_robot_protocol import RobotCommand
    from franky_sim.franka_server import BaseCommand

    @dataclass
    class SetGuidingModeCommand(BaseCommand):
        axes: tuple
        nullspace: bool

        command_type = RobotCommand.kSetGuidingMode
        STRUCT = struct.Struct("<6?" "?")

        @classmethod
        def from_bytes(cls, data, command_id, client_socket):
            *axes, nullspace = cls.STRUCT.unpack(data[: cls.STRUCT.size])
            return cls(command_id, client_socket, tuple(axes), nullspace)

        def handle(self, server):
            self.reply(0)

    original = frs.FrankaRobotServer.__init__

    def init(self, robot, hostname_candidates):
        original(self, robot, hostname_candidates)
        self._FrankaServer__command_class_map[RobotCommand.kSetGuidingMode] = SetGuidingModeCommand
        self._FrankaServer__command_type_map[RobotCommand.kSetGuidingMode.value] = (
            RobotCommand.kSetGuidingMode
        )

    frs.FrankaRobotServer.__init__ = init


def main() -> None:
    reply_connect_as_franka_rs_reads_it()
    host = sys.argv[1]
    if "--accept-guiding" in sys.argv[2:]:
        accept_guiding_mode()
    with MujocoSimulator(enable_visualization=False) as sim:
        sim.add_robot()
        with franky_sim.SimulationServer(sim, hostname_candidates=[host]) as server:
            print(f"READY {host}", flush=True)
            server.run_forever(realtime=True)


if __name__ == "__main__":
    main()
