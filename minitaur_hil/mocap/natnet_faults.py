"""The NatNet server's profiles (what it announces) and fault-injection knobs."""

from __future__ import annotations

from dataclasses import dataclass, field

from minitaur_hil.mocap.natnet_messages import Version

PROFILES: dict[str, tuple[Version, Version]] = {
    # profile: (application version, NatNet version), as Motive 3.1 and Motive 2.1 report them
    "4.1": ((3, 1, 0, 0), (4, 1, 0, 0)),
    "3.1": ((2, 1, 0, 0), (3, 1, 0, 0)),
}


@dataclass
class NatNetFaults:
    """Fault-injection knobs; change them while the server runs (each send reads them afresh).

    :ivar drop_rate: fraction of frames not sent (the frame number still advances, so clients see gaps).
    :ivar duplicate_rate: fraction of frames sent twice (clients must drop the copy).
    :ivar latency_s: system latency the stamps report (mid-exposure this long before transmit), seconds.
    :ivar occluded: body ids reported untracked; like Motive, their last tracked pose is repeated.
    :ivar nan_bodies: body ids whose position is sent as NaN.
    :ivar version_mismatch: send frames in the other layout than the announced NatNet version.
    :ivar announce_version: announce this NatNet version instead of the profile's (e.g. (0, 0, 0, 0)).
    :ivar name_garbage: fill the server-name field after its NUL with junk, as real Motive does.
    :ivar modeldef_unanswered: leave this many model-definition requests unanswered (a lost UDP reply, or a
        Motive busy loading a take): frames stream meanwhile, but a client cannot name their bodies yet.
    """

    drop_rate: float = 0.0
    duplicate_rate: float = 0.0
    latency_s: float = 0.004
    occluded: set[int] = field(default_factory=set)
    nan_bodies: set[int] = field(default_factory=set)
    version_mismatch: bool = False
    announce_version: Version | None = None
    name_garbage: bool = False
    modeldef_unanswered: int = 0
