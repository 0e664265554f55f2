//! CDR encoding: golden bytes from the published ROS 2 / OMG CDR layout, round trips, and
//! malformed input.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use fiveshot_msgs::builtin_interfaces::Time;
use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, RobotStatus, SafetyEvent, SkillChoice,
    Target,
};
use fiveshot_msgs::geometry_msgs::{
    Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Twist, TwistStamped, Vector3,
};
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image, JointState};
use fiveshot_msgs::std_msgs::{
    Bool, Float64, Float64MultiArray, Header, MultiArrayDimension, MultiArrayLayout,
};
use fiveshot_msgs::tf2_msgs::TfMessage;
use fiveshot_msgs::{DecodeErrorKind, Message, decode, encode};

fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame.into(),
    }
}

/// sensor_msgs/JointState, laid out by hand: alignment is relative to the byte after the
/// 4-byte encapsulation header; strings carry their NUL in the length; sequences a u32 count.
#[test]
fn joint_state_golden_bytes() {
    let msg = JointState {
        header: header(1, 2, "a"),
        name: vec!["j1".into()],
        position: vec![1.5],
        velocity: vec![],
        effort: vec![],
    };
    #[rustfmt::skip]
    let expected: Vec<u8> = vec![
        0x00, 0x01, 0x00, 0x00,             // encapsulation: CDR little-endian
        1, 0, 0, 0,                         // 0: stamp.sec
        2, 0, 0, 0,                         // 4: stamp.nanosec
        2, 0, 0, 0, b'a', 0,                // 8: frame_id "a" (len incl. NUL)
        0, 0,                               // 14: pad to 4
        1, 0, 0, 0,                         // 16: name: 1 element
        3, 0, 0, 0, b'j', b'1', 0,          // 20: "j1"
        0,                                  // 27: pad to 4
        1, 0, 0, 0,                         // 28: position: 1 element
        0, 0, 0, 0, 0, 0, 0xf8, 0x3f,       // 32: 1.5 (8-aligned)
        0, 0, 0, 0,                         // 40: velocity: empty
        0, 0, 0, 0,                         // 44: effort: empty
    ];
    assert_eq!(encode(&msg).unwrap(), expected);
    assert_eq!(decode::<JointState>(&expected).unwrap(), msg);
}

#[test]
fn image_golden_bytes() {
    let msg = Image::rgb8(header(10, 20, "cam"), 2, 1, vec![1, 2, 3, 4, 5, 6]);
    #[rustfmt::skip]
    let expected: Vec<u8> = vec![
        0x00, 0x01, 0x00, 0x00,
        10, 0, 0, 0,                        // 0: stamp.sec
        20, 0, 0, 0,                        // 4: stamp.nanosec
        4, 0, 0, 0, b'c', b'a', b'm', 0,    // 8: frame_id
        1, 0, 0, 0,                         // 16: height
        2, 0, 0, 0,                         // 20: width
        5, 0, 0, 0, b'r', b'g', b'b', b'8', 0, // 24: encoding
        0,                                  // 33: is_bigendian
        0, 0,                               // 34: pad to 4
        6, 0, 0, 0,                         // 36: step
        6, 0, 0, 0, 1, 2, 3, 4, 5, 6,       // 40: data
    ];
    assert_eq!(encode(&msg).unwrap(), expected);
    assert_eq!(decode::<Image>(&expected).unwrap(), msg);
    msg.validate().unwrap();
}

/// Big-endian CDR (`00 00`) from a foreign publisher decodes too.
#[test]
fn big_endian_payload_decodes() {
    #[rustfmt::skip]
    let bytes = [0x00, 0x00, 0x00, 0x00, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0];
    assert_eq!(decode::<Float64>(&bytes).unwrap().data, 1.5);
}

fn round_trip<M: Message + PartialEq + std::fmt::Debug>(msg: &M) {
    let bytes = encode(msg).unwrap();
    assert_eq!(&decode::<M>(&bytes).unwrap(), msg, "{}", M::type_name());
    // Every strict prefix fails cleanly (or, for prefixes that only cut padding, decodes equal).
    for cut in 0..bytes.len() {
        if let Ok(m) = decode::<M>(&bytes[..cut]) {
            assert_eq!(
                &m,
                msg,
                "{} decoded a different value from {cut} bytes",
                M::type_name()
            );
        }
    }
}

fn pose() -> Pose {
    Pose {
        position: Point {
            x: 0.3,
            y: -0.1,
            z: 0.25,
        },
        orientation: Quaternion {
            x: 1.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        },
    }
}

#[test]
fn every_type_round_trips() {
    let h = header(1_765_000_000, 123_456_789, "base_link");
    round_trip(&Time {
        sec: -3,
        nanosec: 7,
    });
    round_trip(&h);
    round_trip(&Bool { data: true });
    round_trip(&Float64 { data: -2.5e-7 });
    round_trip(&Float64MultiArray {
        layout: MultiArrayLayout {
            dim: vec![MultiArrayDimension {
                label: "joints".into(),
                size: 6,
                stride: 6,
            }],
            data_offset: 0,
        },
        data: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
    });
    round_trip(&PoseStamped {
        header: h.clone(),
        pose: pose(),
    });
    round_trip(&TwistStamped {
        header: h.clone(),
        twist: Twist {
            linear: Vector3 {
                x: 0.1,
                y: 0.0,
                z: -0.2,
            },
            angular: Vector3 {
                x: 0.0,
                y: 0.3,
                z: 0.0,
            },
        },
    });
    round_trip(&TfMessage {
        transforms: vec![TransformStamped {
            header: h.clone(),
            child_frame_id: "tool0".into(),
            transform: Transform {
                translation: Vector3 {
                    x: 1.0,
                    y: 2.0,
                    z: 3.0,
                },
                rotation: Quaternion::default(),
            },
        }],
    });
    round_trip(&JointState {
        header: h.clone(),
        name: fiveshot_names(),
        position: vec![0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
        velocity: vec![0.0; 6],
        effort: vec![1.0; 6],
    });
    round_trip(&Image::rgb8(h.clone(), 3, 2, (0..18).collect()));
    round_trip(&CompressedImage {
        header: h.clone(),
        format: "jpeg".into(),
        data: vec![0xff, 0xd8, 0xff],
    });
    round_trip(&CameraInfo::pinhole(
        h.clone(),
        640,
        480,
        42f64.to_radians(),
    ));
    round_trip(&Clock {
        clock: Time {
            sec: 12,
            nanosec: 500,
        },
    });
    round_trip(&Target {
        header: h.clone(),
        mode: Target::MODE_TCP_POSE,
        joint_names: vec![],
        joint_positions: vec![],
        tcp_pose: pose(),
        tcp_twist: Twist::default(),
        has_gripper: true,
        gripper_opening_m: 0.04,
        source: "teleop/keyboard".into(),
    });
    round_trip(&GripperState {
        header: h.clone(),
        opening_m: 0.085,
        velocity_m_s: 0.0,
        commanded_opening_m: 0.085,
        force_n: 0.0,
        object_detected: false,
    });
    round_trip(&EpisodeEvent {
        header: h.clone(),
        kind: EpisodeEvent::END_SUCCESS,
        episode_index: 4,
        task_id: "pick_place_bowl".into(),
        instruction: "put the red block in the bowl".into(),
        seed: 42,
        tier: "wide".into(),
        operator_name: "ada".into(),
        note: String::new(),
    });
    round_trip(&ActionChunk {
        header: h.clone(),
        dt_s: 0.1,
        horizon: 2,
        action_dim: 3,
        action_names: vec!["x".into(), "y".into(), "z".into()],
        actions: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        skill_codes: vec![3, 11],
    });
    round_trip(&SkillChoice {
        header: h.clone(),
        codes: vec![3, 11],
        probabilities: vec![0.875, 0.25],
    });
    round_trip(&Attention {
        header: h.clone(),
        cameras: vec!["front".into(), "wrist".into()],
        queries: 1,
        rows: 1,
        cols: 2,
        weights: vec![0.5, 0.25, 0.125, 0.125],
    });
    round_trip(&SafetyEvent {
        header: h.clone(),
        rule: "out_of_limit".into(),
        message: "elbow_joint 3.3 rad exceeds 3.14".into(),
        joint: "elbow_joint".into(),
        value: 3.3,
        limit: std::f64::consts::PI,
        action: SafetyEvent::REJECTED,
    });
    round_trip(&RobotStatus {
        header: h,
        robot_model: "ur3".into(),
        driver: "sim".into(),
        motion_state: "holding".into(),
        motion_enabled: true,
        program_running: true,
        safety_mode: "NORMAL".into(),
        speed_scaling: 1.0,
        real_time_factor: 5.2,
    });
}

fn fiveshot_names() -> Vec<String> {
    [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ]
    .map(String::from)
    .to_vec()
}

#[test]
fn malformed_payloads_are_errors_that_name_the_type() {
    let err = decode::<JointState>(&[0x00]).unwrap_err();
    assert!(matches!(err.kind, DecodeErrorKind::NoHeader));
    assert!(
        err.to_string().contains("sensor_msgs/msg/JointState"),
        "{err}"
    );

    let err = decode::<JointState>(&[0x00, 0x0b, 0, 0, 1, 2, 3, 4]).unwrap_err();
    assert!(
        matches!(err.kind, DecodeErrorKind::UnsupportedEncapsulation(_)),
        "{err}"
    );

    // A JointState payload read as an Image: fields do not line up.
    let js = encode(&JointState {
        header: header(1, 2, "x"),
        name: fiveshot_names(),
        position: vec![0.0; 6],
        velocity: vec![],
        effort: vec![],
    })
    .unwrap();
    assert!(decode::<Image>(&js).is_err());

    // A string length far beyond the payload.
    let bytes = [
        0x00, 0x01, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 0xff, 0xff, 0xff, 0x7f,
    ];
    let err = decode::<Header>(&bytes).unwrap_err();
    assert!(matches!(err.kind, DecodeErrorKind::Body(_)), "{err}");

    // A bool that is neither 0 nor 1.
    let err = decode::<Bool>(&[0x00, 0x01, 0, 0, 7]).unwrap_err();
    assert!(err.to_string().contains("Bool"), "{err}");

    // Trailing garbage beyond alignment padding.
    let mut bytes = encode(&Float64 { data: 1.0 }).unwrap();
    bytes.extend_from_slice(&[0; 8]);
    assert!(matches!(
        decode::<Float64>(&bytes).unwrap_err().kind,
        DecodeErrorKind::TrailingBytes(8)
    ));
}

/// Seeded random bytes behind a valid header never panic the decoder.
#[test]
fn random_payloads_never_panic() {
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for _ in 0..20_000 {
        let len = (next() % 96) as usize;
        let mut bytes = vec![0x00, 0x01, 0x00, 0x00];
        bytes.extend((0..len).map(|_| (next() % 7) as u8)); // small values make lengths plausible
        let _ = decode::<JointState>(&bytes);
        let _ = decode::<Image>(&bytes);
        let _ = decode::<CameraInfo>(&bytes);
        let _ = decode::<Target>(&bytes);
        let _ = decode::<TfMessage>(&bytes);
    }
}

#[test]
fn image_validation_names_the_mismatch() {
    let mut img = Image::rgb8(Header::default(), 4, 4, vec![0; 47]);
    let err = img.validate().unwrap_err().to_string();
    assert!(
        err.contains("4x4 rgb8") && err.contains("48 bytes"),
        "{err}"
    );
    img.encoding = "yuv422".into();
    assert!(img.validate().unwrap_err().to_string().contains("yuv422"));
}

/// A crafted image whose width times bytes per pixel overflows u32 (a few dozen bytes on the
/// wire) is an error, not a panic: it decodes, then validation refuses it.
#[test]
fn crafted_image_sizes_are_errors_not_panics() {
    for (width, height, encoding) in [
        (u32::MAX, 1, "rgb8"),
        (u32::MAX / 2, 3, "bgra8"),
        (0x5555_5556, 1, "rgb8"),
        (u32::MAX, u32::MAX, "mono8"),
    ] {
        let img = Image {
            header: Header::default(),
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 0,
            step: 7,
            data: vec![1, 2, 3],
        };
        let bytes = encode(&img).unwrap();
        let back: Image = decode(&bytes).unwrap();
        let err = back.validate().unwrap_err().to_string();
        assert!(
            err.contains(&format!("{width}x{height} {encoding}")),
            "{err}"
        );
    }
}
