"""The bottom vocabulary every layer may import: scan geometry (``scan``), supervisor states, commands and
reasons (``states``), the estimate record (``estimate``), the control process's feedback/command records
(``records``), injected clocks (``clock``) and the errors that reach an operator (``errors``).

It imports nothing of retinject's other layers (numpy only); see docs/ARCHITECTURE.md for the layers."""
