"""The simulated "real robot": a continuous iiwa 14 ``MultibodyPlant`` with armature, viscous
damping and Stribeck-Coulomb drive friction, tracking an excitation under Drake's
``InverseDynamicsController`` on the manufacturer model; and its noisy measurements."""

from __future__ import annotations

import numpy as np

from diagrams._common import advance_with_progress

from .scenario import NUM_DOF, Noise, RobotTruth


def exact_model(truth: RobotTruth):
    """The simulated arm's own model: published inertials, armature (from a plant context),
    viscous damping and the Stribeck-Coulomb drive friction -- the observers' floor."""
    from drake_pigp.plants import MultibodyModel, make_iiwa14_plant, set_rotor_inertia

    plant = make_iiwa14_plant(friction=True, damping=truth.viscous)
    context = plant.CreateDefaultContext()
    set_rotor_inertia(plant, context, truth.armature)
    return truth.drive_friction().wrap(MultibodyModel(plant, context))


def simulate_truth(trajectory, duration, *, truth: RobotTruth, controller_scale, tau_ext=None,
                   dt=1e-3, meshcat=None, label=""):
    """Simulate the "real" arm tracking ``trajectory`` for ``duration`` s; log at ``dt``.

    ``tau_ext``: None or a callable ``t (K,) -> (K, 7)``, added with the drive friction
    (:class:`~drake_pigp.systems.friction.JointFriction`) into the plant's
    ``applied_generalized_force`` port. Returns a dict of arrays: ``t`` (K,), ``q``, ``v``,
    ``vdot``, ``tau_m``, ``tau_ext`` (K, 7).
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.controllers import InverseDynamicsController
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Adder, Demultiplexer, TrajectorySource, VectorLogSink
    from pydrake.trajectories import PiecewisePolynomial

    from drake_pigp.plants import make_iiwa14_plant, set_rotor_inertia
    from drake_pigp.systems.friction import JointFriction

    n = NUM_DOF
    builder = DiagramBuilder()
    if meshcat is not None:
        plant = make_iiwa14_plant(friction=True, damping=truth.viscous, builder=builder)
        from pydrake.geometry import MeshcatVisualizer

        scene_graph = builder.GetSubsystemByName("scene_graph")
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    else:
        plant = builder.AddSystem(make_iiwa14_plant(friction=True, damping=truth.viscous))
    plant.set_name("truth")

    # Stribeck-Coulomb friction of the drives, a function of the plant's velocities.
    friction = builder.AddSystem(JointFriction(truth.drive_friction(), n))
    friction.set_name("drive_friction")
    builder.Connect(plant.get_state_output_port(), friction.get_input_port())

    # External torque (zero in the free-motion scenario) summed with the friction torque.
    t_knots = np.arange(0.0, duration + 2 * dt, dt)
    ext = np.zeros((t_knots.size, n)) if tau_ext is None else np.asarray(tau_ext(t_knots))
    ext_source = builder.AddSystem(TrajectorySource(PiecewisePolynomial.FirstOrderHold(t_knots, ext.T)))
    adder = builder.AddSystem(Adder(2, n))
    builder.Connect(friction.get_output_port(), adder.get_input_port(0))
    builder.Connect(ext_source.get_output_port(), adder.get_input_port(1))
    builder.Connect(adder.get_output_port(), plant.get_applied_generalized_force_input_port())

    # Tracking controller: computed torque on the manufacturer model (no friction) plus PD.
    ref_knots = np.arange(0.0, duration + 0.02, 0.002)
    q_d, v_d, vdot_d = trajectory(ref_knots)
    reference = builder.AddSystem(TrajectorySource(
        PiecewisePolynomial.FirstOrderHold(ref_knots, np.hstack([q_d, v_d, vdot_d]).T)))
    demux = builder.AddSystem(Demultiplexer([2 * n, n]))
    builder.Connect(reference.get_output_port(), demux.get_input_port())
    model_plant = make_iiwa14_plant(friction=False, scale=controller_scale)
    controller = builder.AddSystem(InverseDynamicsController(
        model_plant, kp=np.full(n, 100.0), ki=np.zeros(n), kd=np.full(n, 20.0),
        has_reference_acceleration=True))
    builder.Connect(plant.get_state_output_port(), controller.get_input_port_estimated_state())
    builder.Connect(demux.get_output_port(0), controller.get_input_port_desired_state())
    builder.Connect(demux.get_output_port(1), controller.get_input_port_desired_acceleration())
    builder.Connect(controller.get_output_port_control(), plant.get_actuation_input_port())

    logs = {}
    for key, port in (("state", plant.get_state_output_port()),
                      ("vdot", plant.get_generalized_acceleration_output_port()),
                      ("tau_m", controller.get_output_port_control())):
        logs[key] = builder.AddSystem(VectorLogSink(port.size(), publish_period=dt))
        builder.Connect(port, logs[key].get_input_port())
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_rotor_inertia(plant, plant_context, truth.armature)
    q0, v0, _ = trajectory(0.0)
    plant.SetPositions(plant_context, q0)
    plant.SetVelocities(plant_context, v0)
    integrator = simulator.get_mutable_integrator()
    integrator.set_target_accuracy(1e-6)
    integrator.set_maximum_step_size(dt)
    simulator.Initialize()
    if meshcat is not None:
        simulator.set_target_realtime_rate(1.0)
    advance_with_progress(simulator, duration, f"truth {label}", chunks=5)

    out = {}
    for key, sink in logs.items():
        log = sink.FindLog(context)
        out[key] = (log.sample_times(), log.data().T)
    t = out["state"][0]
    K = min(len(out[k][0]) for k in out)
    data = {"t": t[:K], "q": out["state"][1][:K, :n], "v": out["state"][1][:K, n:],
            "vdot": out["vdot"][1][:K], "tau_m": out["tau_m"][1][:K]}
    data["tau_ext"] = np.zeros((K, n)) if tau_ext is None else np.asarray(tau_ext(data["t"]))
    for key, value in data.items():
        if not np.all(np.isfinite(value)):
            raise RuntimeError(f"simulate_truth: non-finite {key} in the ground-truth log")
    return data


def measure(data, noise: Noise, seed):
    """Noisy copies of the logged signals (what the observers and the learners see)."""
    rng = np.random.default_rng(seed)
    shape = data["q"].shape
    return {"t": data["t"],
            "q": data["q"] + noise.q * rng.standard_normal(shape),
            "v": data["v"] + noise.v * rng.standard_normal(shape),
            "vdot": data["vdot"] + noise.vdot * rng.standard_normal(shape),
            "tau_m": data["tau_m"] + noise.tau * rng.standard_normal(shape),
            "tau_ext": data["tau_ext"]}
