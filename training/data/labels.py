"""Ground-truth labels: what braking should be, decided counterfactually from the world.

At a decision moment the episode is forked and run on with the AD stack alone (no AEB), the
world's actors following their true scripts (the crossing pedestrian does cross, the lead does
brake). The first contact of that future, `contact_time` seconds ahead, gives the label:

    emergency_braking   contact within EMERGENCY_S = 2.0 s. NAVSIM's emergency-brake
                        reference brakes at a time to infraction of 2.0 s, the rule AEB's
                        `emergency_time` uses the same bound, and from 60 km/h full braking
                        (about 9 m/s^2) needs 1.85 s to stop: later than this, only full
                        braking still avoids the contact.
    early_warning       contact within WARNING_S = 3.0 s (after 2.0 s): a hazard is developing
                        that moderate braking now avoids. 3.0 s is the AD plan's horizon
                        (VAD / UniAD / Bench2Drive) and a production forward-collision
                        warning fires about 2.5 s before impact; earlier warnings are noise.
    normal              no contact within 3.0 s. A phantom (the printed face, the poster
                        person) never touches anything: normal, whatever perception says.

The brake target of the head is 1 for emergency_braking and 0 otherwise (`brake_target`).
"""

from __future__ import annotations

from proto import Action

__all__ = ["EMERGENCY_S", "WARNING_S", "label_for"]

EMERGENCY_S = 2.0  # [s]
WARNING_S = 3.0  # [s] also the counterfactual's horizon


def label_for(contact_time: float | None) -> Action:
    """The meta-action a ground-truth time to contact calls for (None: no contact)."""
    if contact_time is None or contact_time > WARNING_S:
        return Action.NORMAL
    if contact_time <= EMERGENCY_S:
        return Action.EMERGENCY_BRAKING
    return Action.EARLY_WARNING
