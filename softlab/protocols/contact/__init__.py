"""Contact campaigns on Squishy (Squishy, sec. IV): record them, train on them, detect live.

``record-contact`` runs ``protocols/squishy-contact.toml``: a free-space sweep (the paper's
validation motion), then for every pressure a settle and a free-space reference (the bounding
sphere's centre) and every label x trial, in a seeded random order: a push held and released.
On a simulator the pusher is commanded through the ``t`` command (docs/contact.md); on a real rig
the operator is told where to push and the bounding-sphere detector confirms each event.

Labels live in the session's ``events`` as ``phase`` events (docs/contact.md): ``trial`` (trial
id, label, disc, direction, pressure, depth), ``contact`` (the push starts, or the detector saw
it), ``release``, ``skipped``; ``reference`` windows hold the free-space tip. The labelled samples
of a trial are those between its ``contact`` and ``release`` events whose tip lies outside the
bounding sphere (:func:`load_campaign` recomputes it, so a file needs nothing else).

The model file is a skops file (data, never code) holding a dict: the fitted Pipeline, its
feature list, label names, rig, bounding spheres, evaluation and training-data provenance.

One module per part of the family: ``declared.py`` (the campaign's declaration, its loading and
the rig's side), ``campaign.py`` (the plan and ``record-contact``), ``training.py``,
``detection.py`` and ``photocells.py``; this package re-exports their interface.
"""

from __future__ import annotations

from softlab.formats.contact_model import load_model, save_model
from softlab.protocols.contact.campaign import (
    TipMonitor,
    campaign_mode,
    campaign_plan,
    record_contact,
    sweep_plan,
)
from softlab.protocols.contact.declared import (
    CONTACT,
    DEFAULT_PROTOCOL,
    DETECT_PROTOCOL,
    FIELDS,
    MAX_SWEEP_STEPS,
    POLL_S,
    PROTOCOL,
    SETTLE_S,
    SETTLE_STEP_PA,
    ContactParams,
    check_against_rig,
    check_params,
    has_pusher,
    load_protocol,
    sphere_radius,
    tip_positions,
    tracker_columns,
    wire_targets,
)
from softlab.protocols.contact.detection import (
    ContactDetector,
    DetectReport,
    check_detect,
    detect_contact,
    passive_plan,
    push_plan,
    replay_truth,
)
from softlab.protocols.contact.photocells import (
    fit_photocell_session,
    save_photocell_calibration,
)
from softlab.protocols.contact.training import (
    Campaign,
    FeatureTrainResult,
    TrainResult,
    _phases,
    check_model_rig,
    load_campaign,
    model_dict,
    train,
    train_features,
    trial_windows,
)

__all__ = ["CONTACT", "Campaign", "ContactDetector", "ContactParams", "DEFAULT_PROTOCOL",
           "DETECT_PROTOCOL", "DetectReport", "FIELDS", "FeatureTrainResult", "MAX_SWEEP_STEPS",
           "POLL_S", "PROTOCOL", "SETTLE_S", "SETTLE_STEP_PA", "TipMonitor", "TrainResult",
           "_phases", "campaign_mode", "campaign_plan", "check_against_rig",
           "check_detect", "check_model_rig", "check_params", "detect_contact",
           "fit_photocell_session", "has_pusher", "load_campaign", "load_model", "load_protocol",
           "model_dict", "passive_plan", "push_plan", "record_contact", "replay_truth",
           "save_model", "save_photocell_calibration", "sphere_radius", "sweep_plan",
           "tip_positions", "tracker_columns", "train", "train_features", "trial_windows",
           "wire_targets"]
