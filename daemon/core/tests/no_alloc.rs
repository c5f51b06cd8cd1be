//! The control core never touches the heap in its cycle functions: a counting global allocator
//! proves it for IK, FK (Newton and Broyden), fuzzy inference, the controller and the plant.

use hiprehab_core::controller::{ControlMode, ControllerConfig, MotorController};
use hiprehab_core::fuzzy;
use hiprehab_core::kinematics::{FkMethod, GeometryConfig, Leg, Mechanism, Pose};
use hiprehab_core::plant::{MotorPlant, PlantConfig};
use hiprehab_rt::alloc_count::{self, CountingAllocator};

/// Counts the allocations of the calling thread only (the test harness's own threads allocate
/// concurrently and must not be counted).
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn control_cycle_functions_do_not_allocate() {
    let mech = Mechanism::new(&GeometryConfig::default(), Leg::Left);
    let mut ctrls = [ControlMode::FuzzyPd, ControlMode::Pd, ControlMode::FuzzyPd].map(|mode| {
        MotorController::new(
            ControllerConfig {
                mode,
                ..ControllerConfig::default()
            },
            0.001,
        )
    });
    let mut plants = [(); 3].map(|_| MotorPlant::new(PlantConfig::default()));
    let mut guess = Pose::ZERO;
    // Warm up once (nothing lazily initialised may hide in the first call).
    let _ = mech.ik(&Pose::ZERO);
    assert!(
        alloc_count::is_active(),
        "the counting allocator must count this thread"
    );
    let before = alloc_count::thread_allocs();
    let mut checksum = 0.0;
    for k in 0..5000 {
        let t = k as f64 * 0.001;
        let pose = Pose::new(
            0.5 * (std::f64::consts::TAU * t).sin(),
            0.2 * (3.1 * t).sin(),
            0.1 * (1.3 * t).cos(),
        );
        let ik = mech.ik(&pose).unwrap();
        let mut meas = [0.0; 3];
        for i in 0..3 {
            meas[i] = plants[i].encoder_joint_angle_rad();
            let out = ctrls[i].step(ik.theta_rad[i], 0.0, meas[i]);
            plants[i].step(out.u_v, 0.001, 0.0);
            checksum += out.u_v;
        }
        let method = if k % 2 == 0 {
            FkMethod::Newton
        } else {
            FkMethod::Broyden
        };
        if let Ok(fk) = mech.fk(&meas, &guess, method) {
            guess = fk.pose;
        }
        let f = fuzzy::infer(t.sin() * 3.0, t.cos() * 3.0);
        checksum += f.u_kp + f.u_kd;
        let _ = mech.ik(&Pose::new(f64::NAN, 0.0, 0.0));
        let _ = mech.ik(&Pose::from_deg(150.0, 0.0, 0.0));
    }
    let after = alloc_count::thread_allocs();
    assert!(checksum.is_finite());
    assert_eq!(after - before, 0, "heap allocations in the control cycle");
}
