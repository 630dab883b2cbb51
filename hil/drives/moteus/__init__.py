"""moteus (mjbots) over CAN FD: one servo drives the cart, the pendulum's encoder is on its
auxiliary port.

* ``registers`` - the register protocol (subframes, types, scaling), from moteus' reference;
* ``scaling`` - the wire's effect on values (float32 revolutions and N m), shared by all paths;
* ``drive`` - the controller's side (``MoteusDrive``), frames built by the `moteus` library;
* ``servo`` - the emulated servo (``MoteusServo``): modes, watchdog, replies;
* ``runners`` - the emulator process loop (``run_servo``);
* ``probe`` - ``hil actuator probe --actuator moteus`` (identification registers).

The pendulum angle: moteus reads up to three encoders (``motor_position.sources.N``); the
pendulum's absolute encoder on the servo's aux2 port is source 1, read as register 0x052
(encoder 1 position, revolutions). One servo id then answers both the motor and the angle in
one reply per cycle, so a cycle is one query, one reply and one command.
"""
