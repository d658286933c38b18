//! Reads that need no codec: a metadata record, a side topic's raw bytes.

use super::*;

/// The key-value pairs of the first metadata record called `name`, if the file has one.
/// Uses the summary's metadata index; files without one have no readable metadata here.
pub fn read_metadata(
    path: impl AsRef<Path>,
    name: &str,
) -> Result<Option<BTreeMap<String, String>>, McapIoError> {
    let path = path.as_ref();
    let mmap = scan::map_file(path)?;
    let Some(summary) = scan::read_summary(path, &mmap)? else {
        return Ok(None);
    };
    let Some(index) = summary.metadata_indexes.iter().find(|i| i.name == name) else {
        return Ok(None);
    };
    let record = mcap::read::metadata(&mmap, index).map_err(|source| McapIoError::Mcap {
        path: path.to_path_buf(),
        context: format!("reading metadata `{name}`"),
        source,
    })?;
    Ok(Some(record.metadata))
}

/// Every message on `topic` as `(log time, raw bytes)`, in file order, whatever its schema:
/// for small side topics the engine reads without a codec (the gripper state). Empty when the
/// file has no such topic.
pub fn read_raw_topic(path: &Path, topic: &str) -> Result<Vec<(u64, Vec<u8>)>, McapIoError> {
    let mmap = scan::map_file(path)?;
    // Our own bounds-checked scan, not the `mcap` crate's linear reader: that one reserves
    // whatever length a damaged string claims before reading it.
    let mut channels = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    scan::scan_linear(path, &mmap, &mut |item| {
        match item {
            scan::Item::Channel {
                id, topic: name, ..
            } if name == topic => {
                channels.insert(id);
            }
            scan::Item::Message {
                channel_id,
                log_time,
                data,
                ..
            } if channels.contains(&channel_id) => out.push((log_time, data.to_vec())),
            _ => {}
        }
        Ok(())
    })?;
    Ok(out)
}
