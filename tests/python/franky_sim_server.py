"""Runs the franky-sim MuJoCo FR3 headless on one loopback address for the Franka bridge tests.

Usage: franky_sim_server.py HOST   (e.g. 127.0.3.7; FCI on HOST:1337, the gripper beside it)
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
    reads, and changes nothing else in the simulator."""
    import struct
    from franky_sim import franka_server as fs

    def handle(self, server, command_type_struct="I"):
        if server.udp_connected:
            return
        payload = struct.pack("<BH", fs.ConnectStatus.kSuccess.value, server.library_version)
        header = fs.MessageHeader(self.command_type, self.command_id, len(payload))
        self.client_socket.sendall(
            header.to_bytes(command_type_struct=command_type_struct) + payload
        )
        server._setup_udp_connection(self.network_udp_port)

    fs.ConnectCommand.handle = handle


def main() -> None:
    reply_connect_as_franka_rs_reads_it()
    host = sys.argv[1]
    with MujocoSimulator(enable_visualization=False) as sim:
        sim.add_robot()
        with franky_sim.SimulationServer(sim, hostname_candidates=[host]) as server:
            print(f"READY {host}", flush=True)
            server.run_forever(realtime=True)


if __name__ == "__main__":
    main()
