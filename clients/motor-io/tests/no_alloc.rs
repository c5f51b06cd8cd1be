//! motor-io's per-cycle path never touches the heap: a counting global allocator proves it for
//! the engine with the `sim` backend (valid, invalid and stale commands, the watchdog, shutdown).

use hiprehab_core::plant::PlantConfig;
use hiprehab_motor_io::{EngineConfig, MotorIo, SimBackend};
use hiprehab_rt::alloc_count::{self, CountingAllocator};
use hiprehab_shm::{MotorCommand, MotorDrive, LEG_MASK_BOTH};

/// Counts the calling thread's allocations only (the test harness allocates concurrently).
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn the_cycle_does_not_allocate() {
    const MS: u64 = 1_000_000;
    let t0 = 1_000_000_000;
    let sim = SimBackend::new(LEG_MASK_BOTH, PlantConfig::default()).unwrap();
    let mut io = MotorIo::new(sim, EngineConfig::new(LEG_MASK_BOTH), t0);
    io.startup(t0);
    let mut now = t0;
    let mut checksum = 0.0;
    assert!(
        alloc_count::is_active(),
        "the counting allocator must count this thread"
    );
    let before = alloc_count::thread_allocs();
    for k in 1..=3000u64 {
        now += MS;
        let mut c = MotorCommand::disabled(k, now - 10_000, LEG_MASK_BOTH);
        c.enable = 1;
        for s in 0..6 {
            c.motors[s] = if k % 7 == 0 {
                MotorDrive::brake()
            } else {
                MotorDrive::voltage(((k as f64) * 0.01).sin() * 30.0)
            };
        }
        match k % 50 {
            13 => c.motors[2].voltage_v = f64::NAN,
            17 => c.timestamp_ns = now - 100 * MS,
            19 => c.motors[4].mode = 42,
            _ => {}
        }
        if (1000..1100).contains(&k) {
            // silence: the watchdog trips and reports slowly
            checksum += io.poll(now).map_or(0.0, |fb| fb.motors[0].angle_rad);
            continue;
        }
        io.on_command(&c, 1 + k % 3, now);
        let fb = io.sample(now);
        checksum += fb.motors[0].angle_rad + fb.motors[5].current_a;
        checksum += io.poll(now).map_or(0.0, |fb| fb.motors[1].velocity_rad_s);
        checksum += io.wait_budget_ns(now) as f64;
    }
    checksum += io.shutdown(now + MS).motors[3].angle_rad;
    let after = alloc_count::thread_allocs();
    assert!(checksum.is_finite());
    assert!(
        io.stats().invalid_commands > 100 && io.stats().timeouts == 1,
        "{:?}",
        io.stats()
    );
    assert_eq!(after - before, 0, "allocations in the motor-io cycle");
}
