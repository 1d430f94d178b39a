"""The contract of a stage core: what the stage runtime drives, and what another implementation of a stage
(``--core MODULE:CALLABLE``) must offer. No Zenoh: a core is a pure function of its state and its inputs.

The three shipped cores (:class:`services.tire_force_rls.core.TireForceRLS`,
:class:`services.state_ckf.core.SRCKFStateFilter` / ``ASRCKFStateFilter``,
:class:`services.mu_sp.core.SimilarityPrincipleFriction` / ``SlipSlopeFriction``) satisfy it; so does any
object with these two methods (``tests/test_contracts.py`` checks the shipped ones). A core may also offer
``seed_consistent(from_outputs, inputs) -> str | None``: whether a resume seed fits the first live sample
(None) or why not (see :mod:`services.common.sequencer`, "Resume").
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable


@runtime_checkable
class StageCore(Protocol):
    """One estimation stage: ``initial_state`` and ``step(state, inputs) -> (state, outputs)``."""

    def initial_state(self, from_outputs: Mapping[str, Any] | None = None) -> Any:
        """The state before the first sample.

        Parameters
        ----------
        from_outputs : mapping, optional
            The stage's own last message seen on the bus (a restart resumes from it); None starts fresh.

        Returns
        -------
        object
            An opaque state, handed back to :meth:`step`.
        """

    def step(self, state: Any, inputs: Mapping[str, Any]) -> tuple[Any, dict]:
        """One sample.

        Parameters
        ----------
        state : object
            From :meth:`initial_state` or the previous :meth:`step`; not modified.
        inputs : mapping
            The fields of the stage's input topics for this sample (envelope stripped), merged.

        Returns
        -------
        (object, dict)
            The new state and the fields of the stage's output message.
        """
