"""Service settings: a TOML file (``--config cell.toml``), then ``ARCPOSE_*`` environment variables.

Complex fields are JSON in the environment, e.g.
``ARCPOSE_TOKENS='[{"name": "ops", "token": "...", "scopes": ["read", "operate"]}]'``; nested
fields use ``__``, e.g. ``ARCPOSE_TRACKER__AT_MM='[2500, 0, 400]'``.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

Scope = Literal["read", "operate", "admin"]


class MqttSettings(BaseModel):
    """The ``[mqtt]`` table of the cell config (``ARCPOSE_MQTT__HOST`` etc. in the environment)."""

    model_config = ConfigDict(extra="forbid")
    host: str = "127.0.0.1"
    port: int = Field(1883, ge=1, le=65535)
    topic_prefix: str = Field("arcpose", min_length=1, max_length=100, pattern=r"^[^#+\s]+$")
    client_id: str | None = Field(None, max_length=128)  # default: arcpose-<cell>-<random>
    username: str | None = None
    password: SecretStr | None = None
    tls: bool = False
    ca_file: Path | None = None  # default: the system's trust store
    cert_file: Path | None = None  # client certificate (mutual TLS)
    key_file: Path | None = None
    tls_insecure: bool = False  # skip the host name check (test brokers only)
    keepalive_s: int = Field(30, ge=5, le=3600)
    qos: Literal[1, 2] = 1
    reconnect_min_s: float = Field(0.2, gt=0, le=60)
    reconnect_max_s: float = Field(10.0, gt=0, le=600)
    publish_timeout_s: float = Field(5.0, gt=0, le=120)
    queue_limit: int = Field(10_000, ge=10)
    retained_jobs: int = Field(20, ge=1, le=10_000)  # jobs whose retained topics are restored


class TokenSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=64)
    token: SecretStr = Field(min_length=16)
    scopes: list[Scope]


class DeviceSettings(BaseModel):
    """A device: ``driver`` ("sim" or a real driver's name) and its address and options."""

    model_config = ConfigDict(extra="forbid")
    driver: str = "sim"
    url: str | None = None  # trackers: tcp://HOST:PORT, socket://HOST:PORT or a serial device
    host: str | None = None  # robots
    port: int | None = None
    map: str | None = None  # Modbus register map (TOML)
    options: dict[str, Any] = Field(default_factory=dict)


class TrackerSettings(DeviceSettings):
    at_mm: tuple[float, float, float] | None = None  # approximate position in the robot base frame


class SimSettings(BaseModel):
    """The simulated cell used when both devices are "sim"."""

    model_config = ConfigDict(extra="forbid")
    seed: int = 0
    real_time_factor: float | None = Field(None, gt=0)
    noise_mm: float | tuple[float, float] = (0.005, 0.0025)
    joints: Literal["realistic", "ideal"] = "realistic"  # the sim arm's joints (docs/joints.md)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ARCPOSE_", env_nested_delimiter="__", extra="forbid")

    cell: str = Field("cell-1", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    robot_model: str = "ha06"  # built-in name or arcpose.robot/1 file of the cell's robot
    database_url: str = "sqlite:///./arcpose.sqlite"
    data_dir: Path = Path("arcpose-data")  # per-job report folders
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    tokens: list[TokenSettings] = Field(default_factory=list)
    robot: DeviceSettings = Field(default_factory=DeviceSettings)
    tracker: TrackerSettings = Field(default_factory=TrackerSettings)
    sim: SimSettings = Field(default_factory=SimSettings)
    trusted_hosts: list[str] = Field(default_factory=lambda: ["127.0.0.1", "localhost", "::1", "testserver"])
    cors_origins: list[str] = Field(default_factory=list)
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    body_timeout_s: float = Field(10.0, gt=0, le=600)  # longest wait for the next part of a request body
    device_timeout_s: float = Field(5.0, gt=0)
    # Threads for the API's blocking work (store queries); default: the CPU count. More threads
    # than cores only queue for the interpreter, and delay the job's thread behind them.
    api_threads: int | None = Field(None, ge=1, le=256)
    mqtt: MqttSettings | None = None  # [mqtt]: publish job events for cell scheduling
    # Where the cell's devices and jobs run: "process", a worker process of their own that
    # ``arcpose serve`` starts (the API is its client, so neither slows the other and an API crash
    # leaves the job measuring); "thread", a thread of the API's process (an app embedded in a
    # test or a script, where nothing forks).
    worker: Literal["process", "thread"] = "process"
    # The worker's nice value: the robot's moves and measurements come before HTTP traffic on a
    # busy machine. Below 0 needs CAP_SYS_NICE (root); refused, the worker keeps the API's and logs it.
    worker_nice: int = Field(-5, ge=-20, le=19)
    # The PNG plots of a calibration job's report folder (errors before and after, joint errors,
    # the accuracy map), the largest CPU cost of a job's end; off, the folder keeps every JSON
    # document, and the dashboard draws its charts from the API as before.
    report_plots: bool = True

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, TomlConfigSettingsSource(settings_cls))

    @property
    def simulated(self) -> bool:
        return self.robot.driver == "sim" and self.tracker.driver == "sim"


def load_settings(config: str | Path | None = None, **overrides: Any) -> Settings:
    """Settings from ``config`` (TOML; optional), then the environment, then ``overrides``."""
    if config is not None and not Path(config).is_file():
        raise FileNotFoundError(f"{config}: no such config file")

    class _FromFile(Settings):
        model_config = SettingsConfigDict(**{**Settings.model_config, "toml_file": config})

    return _FromFile(**overrides)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class UnsafeSettings(Exception):
    """The configuration would expose a machine-moving service without authentication."""


def check_safe(settings: Settings, host: str | None = None) -> None:
    """Refuse open access except on loopback with the simulated cell."""
    if settings.tokens:
        return
    bind = host or settings.host
    if not settings.simulated:
        raise UnsafeSettings("real devices are configured but no API tokens: set ARCPOSE_TOKENS or [[tokens]]")
    if not is_loopback(bind):
        raise UnsafeSettings(f"binding {bind} (not loopback) needs API tokens: set ARCPOSE_TOKENS or [[tokens]]")
