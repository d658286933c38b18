//! The trained network as an ONNX policy in the contract of `schemas/models.md`: the graph
//! written node by node (Conv, Relu, Flatten, Gemm, Sigmoid; opset 17) over the ONNX protobuf
//! messages declared here for `prost` (only the fields we write), with the weights as
//! initializers, a dynamic batch axis, and the preprocessing and training facts in the
//! model's metadata so `policy-infer` prepares images exactly as training did.

use prost::Message;

use super::network::{Dense, Head, Layout, STRIDE};
use crate::models::policy::{PREPROCESS_KEY, Preprocess};

/// Metadata key of the training facts (heads, label units, steps, seed, the trainer).
pub const POLICY_KEY: &str = "dmdflow.policy";
const OPSET: i64 = 17;
const IR_VERSION: i64 = 8;
/// `TensorProto.DataType.FLOAT`.
const FLOAT: i32 = 1;

#[derive(Clone, PartialEq, Message)]
struct ModelProto {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(string, tag = "2")]
    producer_name: String,
    #[prost(string, tag = "3")]
    producer_version: String,
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    opset_import: Vec<OperatorSetIdProto>,
    #[prost(message, repeated, tag = "14")]
    metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, Message)]
struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    domain: String,
    #[prost(int64, tag = "2")]
    version: i64,
}

#[derive(Clone, PartialEq, Message)]
struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    key: String,
    #[prost(string, tag = "2")]
    value: String,
}

#[derive(Clone, PartialEq, Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    name: String,
    #[prost(message, repeated, tag = "5")]
    initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    output: Vec<String>,
    #[prost(string, tag = "3")]
    name: String,
    #[prost(string, tag = "4")]
    op_type: String,
    #[prost(message, repeated, tag = "5")]
    attribute: Vec<AttributeProto>,
}

/// `AttributeProto.AttributeType`: INT = 2, INTS = 7.
#[derive(Clone, PartialEq, Message)]
struct AttributeProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(int64, tag = "3")]
    i: i64,
    #[prost(int64, repeated, tag = "8")]
    ints: Vec<i64>,
    #[prost(int32, tag = "20")]
    r#type: i32,
}

#[derive(Clone, PartialEq, Message)]
struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    data_type: i32,
    #[prost(string, tag = "8")]
    name: String,
    /// Little-endian float32 values.
    #[prost(bytes = "vec", tag = "9")]
    raw_data: Vec<u8>,
}

#[derive(Clone, PartialEq, Message)]
struct ValueInfoProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, optional, tag = "2")]
    r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TypeProto {
    #[prost(message, optional, tag = "1")]
    tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    elem_type: i32,
    #[prost(message, optional, tag = "2")]
    shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, Message)]
struct Dimension {
    #[prost(oneof = "DimValue", tags = "1, 2")]
    value: Option<DimValue>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum DimValue {
    #[prost(int64, tag = "1")]
    Value(i64),
    #[prost(string, tag = "2")]
    Param(String),
}

fn ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.to_owned(),
        i: 0,
        ints: values.to_vec(),
        r#type: 7,
    }
}

fn int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.to_owned(),
        i: value,
        ints: Vec::new(),
        r#type: 2,
    }
}

fn tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: FLOAT,
        name: name.to_owned(),
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn value(name: &str, dims: &[DimValue]) -> ValueInfoProto {
    ValueInfoProto {
        name: name.to_owned(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: FLOAT,
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|d| Dimension {
                            value: Some(d.clone()),
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

fn node(
    op: &str,
    name: &str,
    inputs: &[&str],
    output: &str,
    attribute: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| (*s).to_owned()).collect(),
        output: vec![output.to_owned()],
        name: name.to_owned(),
        op_type: op.to_owned(),
        attribute,
    }
}

/// The graph being written: nodes and initializers in order.
struct Builder<'a> {
    params: &'a [f32],
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
}

impl Builder<'_> {
    /// `Gemm(x, W, b)` with `transB`: `y = x W^T + b`, as `dense_forward` computes.
    fn dense(&mut self, name: &str, layer: &Dense, x: &str, y: &str) {
        let (w, b) = (format!("{name}.weight"), format!("{name}.bias"));
        let weights = &self.params[layer.weight..layer.weight + layer.input * layer.output];
        self.initializers
            .push(tensor(&w, &[layer.output, layer.input], weights));
        self.initializers.push(tensor(
            &b,
            &[layer.output],
            &self.params[layer.bias..layer.bias + layer.output],
        ));
        self.nodes
            .push(node("Gemm", name, &[x, &w, &b], y, vec![int("transB", 1)]));
    }

    /// `Conv` (stride 2, symmetric padding) then `Relu`; returns the activation's name.
    fn conv(&mut self, i: usize, conv: &super::network::Conv, x: &str) -> String {
        let (w, bias) = (format!("conv{i}.weight"), format!("conv{i}.bias"));
        let k = conv.kernel;
        let n = conv.output * conv.input * k * k;
        self.initializers.push(tensor(
            &w,
            &[conv.output, conv.input, k, k],
            &self.params[conv.weight..conv.weight + n],
        ));
        self.initializers.push(tensor(
            &bias,
            &[conv.output],
            &self.params[conv.bias..conv.bias + conv.output],
        ));
        let y = format!("conv{i}");
        let p = conv.pad as i64;
        self.nodes.push(node(
            "Conv",
            &y,
            &[x, &w, &bias],
            &y,
            vec![
                ints("kernel_shape", &[k as i64, k as i64]),
                ints("strides", &[STRIDE as i64, STRIDE as i64]),
                ints("pads", &[p, p, p, p]),
            ],
        ));
        let activated = format!("conv{i}.relu");
        self.unary("Relu", &y, &activated);
        activated
    }

    fn unary(&mut self, op: &str, x: &str, y: &str) {
        self.nodes.push(node(op, y, &[x], y, Vec::new()));
    }
}

/// The ONNX bytes of the network `params` (laid out by `layout`).
pub fn onnx_bytes(
    layout: &Layout,
    params: &[f32],
    preprocess: &Preprocess,
    policy_facts: &serde_json::Value,
) -> Vec<u8> {
    let mut b = Builder {
        params,
        nodes: Vec::new(),
        initializers: Vec::new(),
    };
    let mut x = "image".to_owned();
    for (i, conv) in layout.convs.iter().enumerate() {
        x = b.conv(i, conv, &x);
    }
    // Flatten keeps the [channel, row, column] order the trainer's feature vector has.
    b.nodes.push(node(
        "Flatten",
        "flatten",
        &[&x],
        "features",
        vec![int("axis", 1)],
    ));
    b.dense("trunk", &layout.trunk, "features", "trunk");
    b.unary("Relu", "trunk", "trunk.relu");
    let mut outputs = Vec::new();
    for (head, hidden, out) in &layout.heads {
        let name = head.name();
        b.dense(
            &format!("{name}.hidden"),
            hidden,
            "trunk.relu",
            &format!("{name}.hidden"),
        );
        b.unary(
            "Relu",
            &format!("{name}.hidden"),
            &format!("{name}.hidden.relu"),
        );
        let last = if *head == Head::Gripper {
            format!("{name}.logit")
        } else {
            name.to_owned()
        };
        b.dense(
            &format!("{name}.out"),
            out,
            &format!("{name}.hidden.relu"),
            &last,
        );
        if *head == Head::Gripper {
            b.unary("Sigmoid", &last, name);
        }
        outputs.push(value(
            name,
            &[
                DimValue::Param("batch".to_owned()),
                DimValue::Value(head.width() as i64),
            ],
        ));
    }
    let side = layout.side as i64;
    let graph = GraphProto {
        node: b.nodes,
        name: "dmdflow-policy".to_owned(),
        initializer: b.initializers,
        input: vec![value(
            "image",
            &[
                DimValue::Param("batch".to_owned()),
                DimValue::Value(3),
                DimValue::Value(side),
                DimValue::Value(side),
            ],
        )],
        output: outputs,
    };
    // Invariant: both values are plain data and serialise.
    let preprocess = serde_json::to_string(preprocess).expect("serialisable");
    let model = ModelProto {
        ir_version: IR_VERSION,
        producer_name: "dmdflow train".to_owned(),
        producer_version: env!("CARGO_PKG_VERSION").to_owned(),
        graph: Some(graph),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        metadata_props: vec![
            StringStringEntryProto {
                key: PREPROCESS_KEY.to_owned(),
                value: preprocess,
            },
            StringStringEntryProto {
                key: POLICY_KEY.to_owned(),
                value: policy_facts.to_string(),
            },
        ],
    };
    model.encode_to_vec()
}
