"""Koch v1.1 bridge: Dynamixel Protocol 2.0 on pyserial, torch-free (numpy, pyserial, opencv lazily).

protocol (codec, typed errors) -> bus (one serial port, control tables) -> arm (follower / leader,
calibrated normalised joints) -> teleop / record / env; simulator serves fake arms on ptys;
``python -m rewind_jax.envs.koch`` is the command line. Nothing is imported here, to keep imports cheap.
"""
