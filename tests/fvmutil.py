"""In-process freshness synchronisation for tests that feed frames to a receiver by hand
(no bus between them): the receiver's challenge and the sender's answer, exactly as the
processes exchange them (turbojet_shared/wire/fvm.py, Sender.service)."""

from __future__ import annotations

from turbojet_shared.bus import Sender, monotonic_us
from turbojet_shared.wire.codec import Parser
from turbojet_shared.wire.fvm import NODE_CODES, REQUESTS, RESPONSES, compose, new_trip

_NODE_OF = {v: k for k, v in NODE_CODES.items()}


def challenge(parser: Parser, now_us: int, challenger: Sender | None = None):
    """Take the newest challenge out of ``parser``'s outbox as its process would send it:
    sealed by ``challenger`` (the receiver's own Sender) over its next FV -- the frame, and its
    FV -- or, without a ``challenger``, only the FV (a test that hands the answer over
    directly). The parser's freshness manager is told it went out."""
    fvm = parser.fvm
    target, values = fvm.outbox.pop()
    if challenger is None:
        fv, msg = compose(new_trip(), 1 + fvm.challenges), None
    else:
        fv = challenger.fvm.next(now_us)
        name = REQUESTS[(fvm.node, target)]
        msg = challenger.packer.pack(name, {**values, **challenger.fvm.self_described(fv)},
                                     freshness=fv)
    fvm.sent(target, fv, now_us)
    return msg, fv


def answer(sender: Sender, challenge_fv: int, challenger: str, now_us: int | None = None):
    """The frame ``sender`` answers the challenge sealed over ``challenge_fv`` with, the
    challenge having come from the node ``challenger``."""
    values, fv, extra = sender.fvm.answer(challenge_fv,
                                          sender.clock_us() if now_us is None else now_us)
    name = RESPONSES[(sender.keys.node, challenger)]
    return sender.packer.pack(name, values, freshness=fv, extra=extra)


def sync(parser: Parser, sender: Sender, now_us: int | None = None) -> None:
    """Let ``parser`` (an active receiver) challenge ``sender`` and take its answer."""
    now_us = monotonic_us() if now_us is None else now_us
    fvm = parser.fvm
    assert fvm.challenge(sender.keys.node, now_us, force=True)
    _msg, fv = challenge(parser, now_us)
    frame = parser.update(answer(sender, fv, fvm.node), 0.0, now_us)
    assert frame is not None and fvm.knows(sender.keys.node), "the answer was not taken"


def tester(drill_key: bytes) -> Sender:
    """A drill tool's sender (no bus: pack only)."""
    from turbojet_shared.wire.secoc import KeyRing

    return Sender(None, keys=KeyRing(None, drill_key, node="TESTER"))


def answered_at_once(proc, peer: Sender) -> None:
    """Make ``proc`` (an EcuProcess or PlantProcess fed frames by hand) see ``peer`` answer
    each challenge it sends to ``peer``'s node at once, as a live peer does within a
    frame time (its other sync traffic goes out as before); the answer arrives at the
    challenge's own time on the receiver's clock."""
    parser, service = proc.parser, proc.sender.service
    node = peer.keys.node

    def serve(p: Parser) -> None:
        mine = [c for c in p.fvm.outbox if c[0] == node]
        for c in mine:
            p.fvm.outbox.remove(c)
        service(p)
        for c in mine:
            p.fvm.outbox.append(c)
            sent = p.fvm.challenged_at(node)
            _msg, fv = challenge(p, sent)
            parser.update(answer(peer, fv, p.fvm.node), 0.0, sent)

    proc.sender.service = serve

