//! The daemon's motor-io liveness watch identifies motor-io by the executable its process runs
//! (`/proc/<pid>/exe`), not by a node name anyone can take (issue 11, finding 10).

use hiprehab_shm::testing::TestDomain;
use hiprehabd::daemon::{motor_io_census, motor_io_exe, MOTOR_IO_NODE_PREFIX};

#[test]
fn a_rogue_node_with_motor_ios_name_does_not_count_as_motor_io_alive() {
    let d = TestDomain::new("liveness");
    {
        // this test process is the rogue: its node takes motor-io's name
        let _rogue = d.node(MOTOR_IO_NODE_PREFIX);
        // the motor-io executable is some other program (here: a shell), not this test binary
        let motor_io = motor_io_exe(Some(std::path::Path::new("/bin/sh"))).unwrap();
        assert_eq!(
            motor_io_census(d.config(), &motor_io),
            (0, 0),
            "a node name made a rogue motor-io"
        );
        // the same node counts once its process runs the motor-io executable (here: this binary)
        let me = motor_io_exe(Some(&std::env::current_exe().unwrap())).unwrap();
        assert_eq!(
            motor_io_census(d.config(), &me),
            (1, 0),
            "the executable rule sees motor-io's live node"
        );
        // by executable, whatever the node is called
        let _other = d.node("anything");
        assert_eq!(motor_io_census(d.config(), &me), (2, 0));
    }
    d.assert_clean();
}

#[test]
fn a_missing_motor_io_executable_is_a_clear_error() {
    let e = motor_io_exe(Some(std::path::Path::new("/nonexistent/hiprehab-motor-io")))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/nonexistent/hiprehab-motor-io") && e.contains("--motor-io-exe"),
        "{e}"
    );
}
