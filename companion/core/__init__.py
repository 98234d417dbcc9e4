"""The sans-I/O engagement core, shared by the live service, tlog replay and the offline
simulator: no sockets, no clocks, no globals -- telemetry in, setpoints and events out.

Flow: link.telemetry (typed fixes) -> pipeline -> clock / estimator -> engagement (one
follower) or fleet (a formation) -> outputs (what each profile sends) -> link.commands.
streams holds the stream-rate and TIMESYNC-lag bookkeeping, also pure."""
