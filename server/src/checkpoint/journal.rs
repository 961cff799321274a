//! The journal: one fixed-size, checksummed record per frame tracked since the last state was
//! written (sequence, timestamp, pose, keyframe flag and index). A frame is durable once its
//! record is written; a restart replays the records on top of the state, and a torn last record
//! (a crash mid-append) ends the replay.

use std::path::Path;

use nalgebra::Isometry3;
use scout_slam::EngineError;
use scout_slam::io::codec::fnv1a;
use scout_slam::pipeline::FrameResult;

use super::io;

/// Bytes of one record: sequence, timestamp, pose (7), keyframe flag, keyframe index, checksum.
pub(crate) const RECORD_BYTES: usize = 8 + 8 + 7 * 8 + 1 + 4 + 8;

/// The journal's intact records after `after`; a torn last record (a crash mid-append) ends it.
pub(super) fn read_journal(path: &Path, after: Option<u64>) -> Result<Vec<FrameResult>, EngineError> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path, e)),
    };
    Ok(decode_journal(&bytes, after, path))
}

/// The intact records of a journal's `bytes` after `after`; `path` names the file in the log.
pub(crate) fn decode_journal(bytes: &[u8], after: Option<u64>, path: &Path) -> Vec<FrameResult> {
    let mut out: Vec<FrameResult> = Vec::new();
    for record in bytes.chunks(RECORD_BYTES) {
        let Some(result) = decode_record(record) else {
            tracing::warn!(path = %path.display(), "journal ends in a damaged record; replaying the records before it");
            break;
        };
        let newer = out.last().map(|r| r.sequence).or(after).is_none_or(|last| result.sequence > last);
        if newer {
            out.push(result);
        }
    }
    out
}

pub(crate) fn encode_record(r: &FrameResult) -> [u8; RECORD_BYTES] {
    let mut out = [0u8; RECORD_BYTES];
    let t = r.world_from_camera.translation.vector;
    let q = r.world_from_camera.rotation.into_inner();
    let mut at = 0;
    let mut put = |bytes: &[u8]| {
        out[at..at + bytes.len()].copy_from_slice(bytes);
        at += bytes.len();
    };
    put(&r.sequence.to_le_bytes());
    put(&r.timestamp_s.to_le_bytes());
    for v in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
        put(&v.to_le_bytes());
    }
    put(&[u8::from(r.is_keyframe)]);
    put(&r.keyframe_index.to_le_bytes());
    let hash = fnv1a(&out[..RECORD_BYTES - 8]);
    out[RECORD_BYTES - 8..].copy_from_slice(&hash.to_le_bytes());
    out
}

fn decode_record(record: &[u8]) -> Option<FrameResult> {
    if record.len() != RECORD_BYTES {
        return None;
    }
    let (body, hash) = record.split_at(RECORD_BYTES - 8);
    if u64::from_le_bytes(hash.try_into().ok()?) != fnv1a(body) {
        return None;
    }
    let f64_at = |i: usize| body[i..i + 8].try_into().ok().map(f64::from_le_bytes);
    let sequence = u64::from_le_bytes(body[0..8].try_into().ok()?);
    let v: Vec<f64> = (0..8).map(|i| f64_at(8 + 8 * i)).collect::<Option<_>>()?;
    if v.iter().any(|x| !x.is_finite()) {
        return None;
    }
    // A unit quaternion, as the writer's: normalising a zero (or denormal) one gives NaN
    // (found by fuzzing: fuzz/regressions/journal/), and the state's decoder refuses it too.
    let q = nalgebra::Quaternion::new(v[4], v[5], v[6], v[7]);
    if (q.norm() - 1.0).abs() > 1e-6 {
        return None;
    }
    let rotation = nalgebra::UnitQuaternion::from_quaternion(q);
    let world_from_camera = Isometry3::from_parts(nalgebra::Translation3::new(v[1], v[2], v[3]), rotation);
    let keyframe_index = u32::from_le_bytes(body[73..77].try_into().ok()?);
    Some(FrameResult::pose_only(sequence, v[0], world_from_camera, body[72] != 0, keyframe_index))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::checkpoint::{CheckpointStore, JOURNAL};
    use crate::config::FsyncPolicy;

    fn result(sequence: u64) -> FrameResult {
        let world_from_camera = Isometry3::new(
            nalgebra::Vector3::new(0.1 * sequence as f64, 0.0, 0.2),
            nalgebra::Vector3::new(0.0, 0.01, 0.0),
        );
        FrameResult::pose_only(
            sequence,
            sequence as f64 * 0.1,
            world_from_camera,
            sequence.is_multiple_of(3),
            (sequence / 3) as u32,
        )
    }

    #[test]
    fn journal_records_round_trip_and_a_torn_tail_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::open(dir.path(), 1, FsyncPolicy::Checkpoint).unwrap();
        let mut disk = store.writer("s1");
        for s in 0..5 {
            disk.journal(&result(s)).unwrap();
        }
        let path = disk.dir().join(JOURNAL);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.truncate(bytes.len() - 10);
        std::fs::write(&path, &bytes).unwrap();
        let back = read_journal(&path, Some(1)).unwrap();
        assert_eq!(back.iter().map(|r| r.sequence).collect::<Vec<_>>(), vec![2, 3]);
        let r = &back[0];
        assert!(
            (r.world_from_camera.translation.vector - result(2).world_from_camera.translation.vector).norm() < 1e-12
        );
        assert_eq!((r.is_keyframe, r.keyframe_index), (false, 0));
        assert!(back[1].is_keyframe);
    }

    #[test]
    fn a_record_whose_rotation_is_not_a_unit_quaternion_ends_the_replay() {
        let mut bytes: Vec<u8> = [result(1), result(2)].iter().flat_map(encode_record).collect();
        // Record 2's quaternion (bytes 40..72 of the record) zeroed, its checksum made right.
        let second = &mut bytes[RECORD_BYTES..];
        second[40..72].fill(0);
        let hash = fnv1a(&second[..RECORD_BYTES - 8]);
        second[RECORD_BYTES - 8..].copy_from_slice(&hash.to_le_bytes());
        let back = decode_journal(&bytes, None, Path::new("journal.bin"));
        assert_eq!(back.iter().map(|r| r.sequence).collect::<Vec<_>>(), vec![1]);
    }

    #[test]
    fn synced_journal_records_read_back_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let store = CheckpointStore::open(dir.path(), 1, FsyncPolicy::Frame).unwrap();
        let mut disk = store.writer("s1");
        for s in 0..4 {
            disk.journal(&result(s)).unwrap();
        }
        let back = read_journal(&disk.dir().join(JOURNAL), None).unwrap();
        assert_eq!(back.iter().map(|r| r.sequence).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
    }
}
