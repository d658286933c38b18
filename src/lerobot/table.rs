//! The parquet tables of a dataset with the arrow types LeRobot's loader declares: frames
//! (scalars as `float32`/`int64`, vectors as fixed-size `float32` lists, images as
//! `struct<bytes, path>`), episodes (indices, tasks, ranges, file indices, per-episode
//! stats) and tasks (with the pandas index metadata `pd.read_parquet` needs). One row group
//! per episode, snappy compression, like LeRobot's own writer.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{
    BinaryBuilder, FixedSizeListBuilder, Float32Builder, Float64Builder, Int64Builder, ListBuilder,
    StringBuilder,
};
use arrow_array::{Array, ArrayRef, Float32Array, Int64Array, RecordBatch, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use super::LeRobotError;
use super::layout::{Dtype, Feature, default_features};
use super::stats::{FeatureStats, STAT_KEYS};

/// One feature's values over the frames of an episode.
#[derive(Debug, Clone)]
pub enum Column {
    /// `len` values per frame, frame after frame.
    F32(Vec<f32>),
    I64(Vec<i64>),
    /// Encoded image bytes per frame.
    Png(Vec<Vec<u8>>),
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn arrow_type(f: &Feature) -> DataType {
    match (f.dtype, f.len()) {
        (Dtype::Image | Dtype::Video, _) => DataType::Struct(image_fields()),
        (Dtype::Float32, 1) => DataType::Float32,
        (Dtype::Int64, 1) => DataType::Int64,
        (Dtype::Float32, n) => DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            n as i32,
        ),
        (Dtype::Int64, n) => DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Int64, true)),
            n as i32,
        ),
    }
}

/// The `datasets` feature description of a column, for the `huggingface` schema metadata.
fn hf_feature(f: &Feature) -> Value {
    let value = |dtype: &str| json!({"dtype": dtype, "_type": "Value"});
    match (f.dtype, f.len()) {
        (Dtype::Image | Dtype::Video, _) => json!({"_type": "Image"}),
        (d, 1) => value(d.name()),
        (d, n) => json!({"feature": value(d.name()), "length": n, "_type": "List"}),
    }
}

/// The features stored in the frames parquet (all but videos), then the default columns.
pub fn stored_features(features: &[Feature]) -> Vec<Feature> {
    features
        .iter()
        .filter(|f| f.dtype != Dtype::Video)
        .cloned()
        .chain(default_features())
        .collect()
}

/// The frames schema, with the `huggingface` metadata that lets `datasets` decode images.
pub fn frames_schema(features: &[Feature]) -> SchemaRef {
    let stored = stored_features(features);
    let fields: Vec<Field> = stored
        .iter()
        .map(|f| Field::new(&f.key, arrow_type(f), true))
        .collect();
    let hf: serde_json::Map<String, Value> = stored
        .iter()
        .map(|f| (f.key.clone(), hf_feature(f)))
        .collect();
    let metadata = HashMap::from([(
        "huggingface".to_owned(),
        json!({"info": {"features": hf}}).to_string(),
    )]);
    Arc::new(Schema::new(fields).with_metadata(metadata))
}

/// A batch that cannot be built from the values given: a writer's own mistake, never the
/// user's input, but reported with the facts rather than panicking.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("feature {feature} got values of another type than its dtype")]
    ColumnType { feature: String },
    #[error("{columns} columns for {stored} stored features")]
    ColumnCount { columns: usize, stored: usize },
    #[error(transparent)]
    Arrow(#[from] arrow_schema::ArrowError),
}

fn column_array(f: &Feature, column: &Column) -> Result<ArrayRef, TableError> {
    let n = f.len();
    Ok(match (column, f.dtype, n) {
        (Column::F32(v), Dtype::Float32, 1) => Arc::new(Float32Array::from(v.clone())),
        (Column::I64(v), Dtype::Int64, 1) => Arc::new(Int64Array::from(v.clone())),
        (Column::F32(v), Dtype::Float32, n) => {
            let mut b = FixedSizeListBuilder::with_capacity(
                Float32Builder::with_capacity(v.len()),
                n as i32,
                v.len() / n,
            );
            for frame in v.chunks_exact(n) {
                b.values().append_slice(frame);
                b.append(true);
            }
            Arc::new(b.finish())
        }
        (Column::Png(images), Dtype::Image, _) => {
            let mut bytes = BinaryBuilder::new();
            let mut paths = StringBuilder::new();
            for image in images {
                bytes.append_value(image);
                paths.append_null();
            }
            let arrays: Vec<ArrayRef> = vec![Arc::new(bytes.finish()), Arc::new(paths.finish())];
            Arc::new(StructArray::try_new(image_fields(), arrays, None)?)
        }
        _ => {
            return Err(TableError::ColumnType {
                feature: f.key.clone(),
            });
        }
    })
}

/// One episode's frames as a batch; `columns` in the order of [`stored_features`].
pub fn frames_batch(
    schema: &SchemaRef,
    features: &[Feature],
    columns: &[Column],
) -> Result<RecordBatch, TableError> {
    let stored = stored_features(features);
    if stored.len() != columns.len() {
        return Err(TableError::ColumnCount {
            columns: columns.len(),
            stored: stored.len(),
        });
    }
    let arrays = stored
        .iter()
        .zip(columns)
        .map(|(f, c)| column_array(f, c))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(RecordBatch::try_new(schema.clone(), arrays)?)
}

/// Where one episode's video of one feature lies.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoRef {
    pub key: String,
    pub chunk: u64,
    pub file: u64,
    pub from_secs: f64,
    pub to_secs: f64,
}

/// One row of the episodes table.
#[derive(Debug, Clone)]
pub struct EpisodeRow {
    pub episode_index: i64,
    pub tasks: Vec<String>,
    pub length: i64,
    pub data_chunk: u64,
    pub data_file: u64,
    pub from_index: i64,
    pub to_index: i64,
    pub videos: Vec<VideoRef>,
    /// Per feature, in the order of the dataset's features.
    pub stats: Vec<(String, FeatureStats)>,
}

/// Named columns of a batch under construction.
#[derive(Default)]
struct Columns {
    fields: Vec<Field>,
    arrays: Vec<ArrayRef>,
}

impl Columns {
    fn push(&mut self, name: &str, array: ArrayRef) {
        self.fields
            .push(Field::new(name, array.data_type().clone(), true));
        self.arrays.push(array);
    }

    fn int(&mut self, name: &str, values: Vec<i64>) {
        self.push(name, Arc::new(Int64Array::from(values)));
    }

    fn float(&mut self, name: &str, values: impl Iterator<Item = f64>) {
        let mut b = Float64Builder::new();
        for v in values {
            b.append_value(v);
        }
        self.push(name, Arc::new(b.finish()));
    }

    fn finish(self) -> Result<RecordBatch, TableError> {
        Ok(RecordBatch::try_new(
            Arc::new(Schema::new(self.fields)),
            self.arrays,
        )?)
    }
}

/// The episodes table (all in one file: `meta/episodes/chunk-000/file-000.parquet`).
pub fn episodes_batch(rows: &[EpisodeRow]) -> Result<RecordBatch, TableError> {
    let mut columns = Columns::default();
    columns.int(
        "episode_index",
        rows.iter().map(|r| r.episode_index).collect(),
    );
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for t in &r.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    columns.push("tasks", Arc::new(tasks.finish()));
    columns.int("length", rows.iter().map(|r| r.length).collect());
    columns.int(
        "data/chunk_index",
        rows.iter().map(|r| r.data_chunk as i64).collect(),
    );
    columns.int(
        "data/file_index",
        rows.iter().map(|r| r.data_file as i64).collect(),
    );
    columns.int(
        "dataset_from_index",
        rows.iter().map(|r| r.from_index).collect(),
    );
    columns.int(
        "dataset_to_index",
        rows.iter().map(|r| r.to_index).collect(),
    );
    video_columns(&mut columns, rows);
    stats_columns(&mut columns, rows);
    columns.int("meta/episodes/chunk_index", vec![0; rows.len()]);
    columns.int("meta/episodes/file_index", vec![0; rows.len()]);
    columns.finish()
}

/// `videos/{key}/chunk_index`, `file_index`, `from_timestamp`, `to_timestamp` per video feature.
fn video_columns(columns: &mut Columns, rows: &[EpisodeRow]) {
    let video_keys: Vec<String> = rows
        .first()
        .map(|r| r.videos.iter().map(|v| v.key.clone()).collect())
        .unwrap_or_default();
    for (i, key) in video_keys.iter().enumerate() {
        let video = |r: &EpisodeRow| r.videos.get(i).cloned();
        let pick =
            |f: fn(&VideoRef) -> i64| rows.iter().map(|r| video(r).map_or(0, |v| f(&v))).collect();
        columns.int(
            &format!("videos/{key}/chunk_index"),
            pick(|v| v.chunk as i64),
        );
        columns.int(&format!("videos/{key}/file_index"), pick(|v| v.file as i64));
        columns.float(
            &format!("videos/{key}/from_timestamp"),
            rows.iter().map(|r| video(r).map_or(0.0, |v| v.from_secs)),
        );
        columns.float(
            &format!("videos/{key}/to_timestamp"),
            rows.iter().map(|r| video(r).map_or(0.0, |v| v.to_secs)),
        );
    }
}

/// `stats/{key}/{stat}` per feature: counts as `[n]`, numbers as one list per row, images
/// as LeRobot's (3, 1, 1) nesting.
fn stats_columns(columns: &mut Columns, rows: &[EpisodeRow]) {
    let stat_features: Vec<(String, bool)> = rows
        .first()
        .map(|r| {
            r.stats
                .iter()
                .map(|(k, s)| (k.clone(), s.is_image()))
                .collect()
        })
        .unwrap_or_default();
    for (i, (key, image)) in stat_features.iter().enumerate() {
        let stats = |r: &EpisodeRow| r.stats.get(i).map(|(_, s)| s.clone());
        for stat in STAT_KEYS {
            let array: ArrayRef = if stat == "count" {
                let mut b = ListBuilder::new(Int64Builder::new());
                for r in rows {
                    b.values()
                        .append_value(stats(r).map_or(0, |s| s.count()) as i64);
                    b.append(true);
                }
                Arc::new(b.finish())
            } else if *image {
                let mut b =
                    ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                for r in rows {
                    for v in stats(r).map(|s| s.stat(stat)).unwrap_or_default() {
                        let rows_of_channel = b.values();
                        rows_of_channel.values().values().append_value(v);
                        rows_of_channel.values().append(true);
                        rows_of_channel.append(true);
                    }
                    b.append(true);
                }
                Arc::new(b.finish())
            } else {
                let mut b = ListBuilder::new(Float64Builder::new());
                for r in rows {
                    b.values()
                        .append_slice(&stats(r).map(|s| s.stat(stat)).unwrap_or_default());
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            columns.push(&format!("stats/{key}/{stat}"), array);
        }
    }
}

/// `meta/tasks.parquet`: column `task_index`, the task strings as the pandas index `task`.
pub fn tasks_batch(tasks: &[String]) -> Result<RecordBatch, TableError> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "dmdflow", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("task", DataType::Utf8, true),
    ])
    .with_metadata(HashMap::from([("pandas".to_owned(), pandas.to_string())]));
    let indices: Vec<i64> = (0..tasks.len() as i64).collect();
    let mut names = StringBuilder::new();
    for t in tasks {
        names.append_value(t);
    }
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from(indices)),
            Arc::new(names.finish()),
        ],
    )
    .map_err(TableError::from)
}

/// A parquet file written one row group at a time.
pub struct ParquetFile {
    path: PathBuf,
    writer: ArrowWriter<File>,
}

impl ParquetFile {
    pub fn create(path: &Path, schema: SchemaRef) -> Result<ParquetFile, LeRobotError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(LeRobotError::io("create", dir))?;
        }
        let file = File::create(path).map_err(LeRobotError::io("create", path))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let writer =
            ArrowWriter::try_new(file, schema, Some(props)).map_err(LeRobotError::parquet(path))?;
        Ok(ParquetFile {
            path: path.to_path_buf(),
            writer,
        })
    }

    /// Writes `batch` as one row group.
    pub fn write_row_group(&mut self, batch: &RecordBatch) -> Result<(), LeRobotError> {
        self.writer
            .write(batch)
            .map_err(LeRobotError::parquet(&self.path))?;
        self.writer
            .flush()
            .map_err(LeRobotError::parquet(&self.path))
    }

    pub fn bytes_written(&self) -> u64 {
        self.writer.bytes_written() as u64
    }

    pub fn close(self) -> Result<u64, LeRobotError> {
        let path = self.path;
        let file = self
            .writer
            .into_inner()
            .map_err(LeRobotError::parquet(&path))?;
        file.sync_all().map_err(LeRobotError::io("write", &path))?;
        let len = file
            .metadata()
            .map_err(LeRobotError::io("read", &path))?
            .len();
        Ok(len)
    }
}

/// Writes `batch` as the only row group of a new file.
pub fn write_table(path: &Path, batch: &RecordBatch) -> Result<u64, LeRobotError> {
    let mut file = ParquetFile::create(path, batch.schema())?;
    file.write_row_group(batch)?;
    file.close()
}

/// Every row group of a parquet file, as batches (one per row group).
pub fn read_row_groups(path: &Path) -> Result<Vec<RecordBatch>, LeRobotError> {
    let file = File::open(path).map_err(LeRobotError::io("open", path))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(LeRobotError::parquet(path))?;
    let groups = builder.metadata().num_row_groups();
    let mut out = Vec::with_capacity(groups);
    for g in 0..groups {
        let file = File::open(path).map_err(LeRobotError::io("open", path))?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(LeRobotError::parquet(path))?;
        let rows = builder.metadata().row_group(g).num_rows() as usize;
        let reader = builder
            .with_row_groups(vec![g])
            .with_batch_size(rows.max(1))
            .build()
            .map_err(LeRobotError::parquet(path))?;
        for batch in reader {
            out.push(batch.map_err(LeRobotError::arrow(path))?);
        }
    }
    Ok(out)
}

/// The int64 column `name` of `batch`.
pub fn int_column<'a>(batch: &'a RecordBatch, name: &str) -> Option<&'a Int64Array> {
    batch
        .column_by_name(name)?
        .as_any()
        .downcast_ref::<Int64Array>()
}

/// A named replacement column for [`with_columns`].
pub type NamedColumn = (String, ArrayRef);

/// An int64 column.
pub fn int_array(values: Vec<i64>) -> ArrayRef {
    Arc::new(Int64Array::from(values))
}

/// A `List<Float64>` column (per-episode stats), one list per row.
pub fn f64_list_array(rows: &[Vec<f64>]) -> ArrayRef {
    let mut b = ListBuilder::new(Float64Builder::new());
    for row in rows {
        b.values().append_slice(row);
        b.append(true);
    }
    Arc::new(b.finish())
}

/// `batch` with the columns named in `replace` swapped for new ones of the same type.
pub fn with_columns(
    batch: &RecordBatch,
    replace: &[NamedColumn],
) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let schema = batch.schema();
    let columns = schema
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(field, column)| {
            replace
                .iter()
                .find(|(name, _)| name == field.name())
                .map_or_else(|| column.clone(), |(_, new)| new.clone())
        })
        .collect();
    RecordBatch::try_new(schema, columns)
}

/// The numbers of a vector or scalar numeric column, `width` per row, as f64.
pub fn numeric_values(column: &dyn Array) -> Option<Vec<f64>> {
    use arrow_array::FixedSizeListArray;
    let any = column.as_any();
    if let Some(a) = any.downcast_ref::<Float32Array>() {
        return Some(a.values().iter().map(|&v| f64::from(v)).collect());
    }
    if let Some(a) = any.downcast_ref::<Int64Array>() {
        return Some(a.values().iter().map(|&v| v as f64).collect());
    }
    let list = any.downcast_ref::<FixedSizeListArray>()?;
    // Batches read from a file are never sliced: the values start at the first row.
    let values = list
        .values()
        .slice(0, list.len() * list.value_length() as usize);
    numeric_values(values.as_ref())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectors_are_fixed_size_float32_lists_and_scalars_plain() {
        let features = vec![
            Feature::vector("observation.state", Dtype::Float32, &["x", "y", "z"]),
            Feature::vector("dmd.valid_fraction", Dtype::Float32, &["valid_fraction"]),
        ];
        let schema = frames_schema(&features);
        let state = schema.field_with_name("observation.state").unwrap();
        assert!(
            matches!(state.data_type(), DataType::FixedSizeList(item, 3) if item.data_type() == &DataType::Float32)
        );
        assert_eq!(
            schema
                .field_with_name("dmd.valid_fraction")
                .unwrap()
                .data_type(),
            &DataType::Float32
        );
        assert_eq!(
            schema.field_with_name("timestamp").unwrap().data_type(),
            &DataType::Float32
        );
        assert_eq!(
            schema.field_with_name("index").unwrap().data_type(),
            &DataType::Int64
        );
    }

    #[test]
    fn a_frames_batch_reads_back_with_its_values() {
        let features = vec![Feature::vector("action", Dtype::Float32, &["a", "b"])];
        let schema = frames_schema(&features);
        let columns = vec![
            Column::F32(vec![1.0, 2.0, 3.0, 4.0]),
            Column::F32(vec![0.0, 0.1]),
            Column::I64(vec![0, 1]),
            Column::I64(vec![0, 0]),
            Column::I64(vec![0, 1]),
            Column::I64(vec![0, 0]),
        ];
        let batch = frames_batch(&schema, &features, &columns).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.parquet");
        write_table(&path, &batch).unwrap();
        let back = read_row_groups(&path).unwrap();
        assert_eq!(back.len(), 1);
        let action = numeric_values(back[0].column_by_name("action").unwrap().as_ref()).unwrap();
        assert_eq!(action, vec![1.0, 2.0, 3.0, 4.0]);
    }
}
