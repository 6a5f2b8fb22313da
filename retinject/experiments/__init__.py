"""The paper's protocols in simulation: Table I (``accuracy``), Table II (``targeting``), ablations and the
report. Trials run in lockstep on a simulated clock (``lockstep``) or through the whole real-time daemon."""
