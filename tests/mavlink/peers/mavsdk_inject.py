"""MAVSDK-Python peer: find the autopilot on udpin://127.0.0.1:PORT and inject a motor failure.

Run as a subprocess by the tests (an independent MAVLink implementation: MAVSDK's C++ core in libcmavsdk).
Prints one JSON line: {"result": "SUCCESS" | "DISABLED" | ..., "detail": "..."}.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from mavsdk.asyncio.mavsdk import Configuration, Mavsdk
from mavsdk.asyncio.plugins.failure import FailureAsync
from mavsdk.component_type import ComponentType
from mavsdk.plugins.failure import FailureError, FailureType, FailureUnit


async def main(port: int, motor: int, failure_type: str, timeout_s: float) -> dict[str, str]:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            return {"result": "NO_AUTOPILOT", "detail": f"no autopilot heartbeat within {timeout_s} s"}
        failure = FailureAsync(system)
        try:
            await failure.inject(FailureUnit.SYSTEM_MOTOR, FailureType[failure_type], motor)
        except FailureError as exc:
            return {"result": exc.result.name, "detail": str(exc)}
        return {"result": "SUCCESS", "detail": ""}


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--motor", type=int, required=True)
    parser.add_argument("--type", default="OFF", choices=["OFF", "OK", "STUCK"])
    parser.add_argument("--timeout", type=float, default=10.0)
    args = parser.parse_args()
    out = asyncio.run(main(args.port, args.motor, args.type, args.timeout))
    print(json.dumps(out), flush=True)
    sys.exit(0)
