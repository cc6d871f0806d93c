"""Consistency of the DBC with the rest of the contract, checked when a process starts."""

from __future__ import annotations

from turbojet_shared.wire.codec import DbcError, load_database

__all__ = ["check_contract"]


def check_contract(fuel) -> None:
    """Raise :class:`DbcError` (one line) if the DBC's ``ECU_FUEL_CMD.FuelCmd`` range differs
    from the engine model's fuel limits ``fuel`` (a :class:`~turbojet_shared.model.FuelLimits`):
    the receivers' range check and the actuator limits must be the same numbers."""
    db = load_database()
    try:
        sig = db.get_message_by_name("ECU_FUEL_CMD").get_signal_by_name("FuelCmd")
    except KeyError:
        raise DbcError("DBC: ECU_FUEL_CMD.FuelCmd is missing") from None
    lo, hi = sig.minimum, sig.maximum
    if lo is None or hi is None or abs(lo - fuel.min) > 1e-9 or abs(hi - fuel.max) > 1e-9:
        raise DbcError(f"DBC: ECU_FUEL_CMD.FuelCmd range [{lo}, {hi}] g/s differs from the "
                       f"engine model's fuel limits [{fuel.min}, {fuel.max}] g/s; they must be "
                       "equal (fix the DBC or the model's [fuel])")
