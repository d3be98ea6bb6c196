"""Zenoh key expressions of one robot stack: everything lives under ``mrrctl/<robot>/``."""
from __future__ import annotations

import re
from dataclasses import dataclass

from shared.core.errors import InputError

ROBOT_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
SERVICES = ("controller", "plant", "config_api")


@dataclass(frozen=True)
class Keys:
    robot: str
    root: str  # mrrctl/<robot>
    state: str  # JointState, plant -> controller
    command: str  # TorqueCommand, controller -> plant
    diagnostics: str  # Diagnostics, controller -> anyone
    deployment: str  # DeploymentMsg, config_api -> controller, plant
    reference: str  # ReferenceSetpoint, streamed by any client
    trajectory: str  # TrajectoryRequest, config_api -> controller
    resume: str  # ResumeRequest, operator (mrrctl resume) -> plant: leave the safe state
    topology: str  # Topology, plant -> config_api (answered to queries): the chain the plant detects
    reconfigure: str  # ReconfigureRequest, operator (mrrctl plant reconfigure) -> simulated plant
    identification: str  # JSON, mrrctl identify --live -> the live view: the conformance of each window

    def alive(self, service: str) -> str:
        """Liveliness token key of one service of this robot."""
        if service not in SERVICES:
            raise InputError("keys.alive", f"unknown service {service!r}; known: {list(SERVICES)}")
        return f"{self.root}/alive/{service}"

    def stages(self, service: str) -> str:
        """Key of one service's stage timings (answered to queries when MRRCTL_STAGES=1; services/stages.py)."""
        if service not in SERVICES:
            raise InputError("keys.stages", f"unknown service {service!r}; known: {list(SERVICES)}")
        return f"{self.root}/stages/{service}"

    @property
    def alive_any(self) -> str:
        """Key expression matching every liveliness token of this robot."""
        return f"{self.root}/alive/*"


def check_robot_name(robot) -> str:
    if not isinstance(robot, str) or not ROBOT_NAME.fullmatch(robot):
        raise InputError("robot name", f"{robot!r} must be 1 to 64 characters from A-Z a-z 0-9 _ -")
    return robot


def robot_keys(robot: str) -> Keys:
    root = f"mrrctl/{check_robot_name(robot)}"
    return Keys(robot, root, f"{root}/state", f"{root}/command", f"{root}/diagnostics",
                f"{root}/deployment", f"{root}/reference", f"{root}/trajectory", f"{root}/resume",
                f"{root}/topology", f"{root}/reconfigure", f"{root}/identification")
