"""vservo simulation: MuJoCo scenes (sim/models), the simulated arm (MujocoArm), the eye-in-hand camera (SimCamera) and the CAN drive emulators."""
