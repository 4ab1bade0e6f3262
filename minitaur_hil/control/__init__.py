"""The robot side of data collection: the fixed-rate control loop and everything it needs to run an episode.

Public API (what the training system's collector builds on):

* ``control.opened_robot.open_robot(target) -> OpenedRobot`` — the in-process emulator (lockstep or real time) or
  the hardware of a ``target.RobotTarget`` (or a ``config.RobotConfig``); ``.io`` (``RobotIO``), ``.clock``
  (``LoopClock``), ``.reset_robot()`` (emulator only), ``.close()`` / context manager.
* ``control.loop.ControlLoop(config, io, clock, *, sink=None, operator=None)`` —
  ``run_episode(policy, *, max_steps=None, episode_index=0) -> EpisodeResult`` and
  ``stand(*, duration_s=None) -> StandResult``; ``.status`` (latest ``LoopStatus`` for a live view),
  ``.timing`` (``TimingStats``), ``.supervisor``, ``.safestop``, ``.operator`` (``OperatorStop``).
* ``control.records`` — ``StepRecord`` (one per policy step, ``to_messages()`` = the log channels' messages),
  ``EpisodeResult`` (T+1 observations / 112-d inputs, T actions, online rewards, ``terminated`` xor ``truncated``,
  ``summary()``), ``BoundedSink(consumer, maxsize)`` (the non-blocking sink).
* ``control.preflight.run_preflight(session) -> PreflightReport``; ``control.operator_flow`` (pre-flight,
  episodes, the reset prompt; ``auto_reset`` emulator only).
* ``control.clock`` — ``RealTimeClock``, ``SimClock``; ``control.timing`` — ``TimingStats``, ``TimingSummary``.
* ``control.devices`` — adapters from the drivers to ``robot.io``'s array protocols; ``rig_io`` / ``rig_clock``:
  the loop on the light rig (``can.stand_rig.StandRig``, device models on a stand: tests, benchmarks).

The rest of the robot side: ``robot.legs`` (leg model, smoothing, limits), ``robot.observation`` (12-d obs, 112-d
input), ``robot.mdp`` (reward, termination), ``safety.supervisor`` / ``safety.reasons`` (the pure
supervisor), and ``control.safestop`` (damp, then disable: the actuation procedure of every exit).
"""
