//! Conversions between Python objects and the core crate's flat `f32` buffers, and the mapping
//! of core errors to Python exceptions. Every error names the argument it is about.

use elasticflow_core::CoreError;
use numpy::ndarray::{Array1, Array2};
use numpy::prelude::*;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyUntypedArray};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde_json::{Map, Number, Value};

/// Work above this many elements releases the GIL.
pub const DETACH_ABOVE: usize = 2048;

/// Core errors become `ValueError`s; the message starts with the argument's name.
pub fn core_err(e: CoreError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A float array read from Python: row-major `f32` data and its shape.
pub struct FloatArray {
    pub data: Vec<f32>,
    pub shape: Vec<usize>,
}

fn from_typed<T: numpy::Element + Copy>(
    arr: &Bound<'_, PyArrayDyn<T>>,
    arg: &str,
    conv: impl Fn(T) -> f32,
) -> PyResult<FloatArray> {
    let ro = arr
        .try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{arg}: cannot read the array: {e}")))?;
    let view = ro.as_array();
    let data = match ro.as_slice() {
        Ok(s) => s.iter().map(|&v| conv(v)).collect(),
        Err(_) => view.iter().map(|&v| conv(v)).collect(),
    };
    Ok(FloatArray {
        data,
        shape: view.shape().to_vec(),
    })
}

/// Reads a float32/float64 numpy array (any strides), or a nested sequence of numbers, as `f32`.
/// Integer/bool/object numpy arrays raise `TypeError`; a wrong number of dimensions `ValueError`.
pub fn read_floats(obj: &Bound<'_, PyAny>, arg: &str, ndims: &[usize]) -> PyResult<FloatArray> {
    let arr = if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        from_typed(a, arg, |v| v)?
    } else if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        from_typed(a, arg, |v| v as f32)?
    } else if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Err(PyTypeError::new_err(format!(
            "{arg}: expected a float32 or float64 array, got dtype {}",
            a.dtype()
        )));
    } else if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let np = obj.py().import("numpy")?;
        let converted = np.call_method1("asarray", (obj, "float64")).map_err(|e| {
            PyTypeError::new_err(format!(
                "{arg}: expected a float array or a (nested) sequence of numbers: {e}"
            ))
        })?;
        let a = converted.cast::<PyArrayDyn<f64>>().map_err(|_| {
            PyTypeError::new_err(format!("{arg}: could not convert to a float64 array"))
        })?;
        from_typed(a, arg, |v| v as f32)?
    } else {
        return Err(PyTypeError::new_err(format!(
            "{arg}: expected a float32 or float64 numpy array, got {}",
            obj.get_type().name()?
        )));
    };
    if !ndims.contains(&arr.shape.len()) {
        let want: Vec<String> = ndims.iter().map(|d| format!("{d}-D")).collect();
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a {} array, got shape {:?}",
            want.join(" or "),
            arr.shape
        )));
    }
    Ok(arr)
}

/// Reads an `ndim`-D array of times (or any float/int sequence) as `f64`, without rounding to
/// f32: the row-major values and the shape.
pub fn read_f64_array(
    obj: &Bound<'_, PyAny>,
    arg: &str,
    ndim: usize,
) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let np = obj.py().import("numpy")?;
    let arr = np.call_method1("asarray", (obj, "float64")).map_err(|e| {
        PyTypeError::new_err(format!(
            "{arg}: expected a {ndim}-D float array or sequence: {e}"
        ))
    })?;
    let arr = arr
        .cast::<PyArrayDyn<f64>>()
        .map_err(|_| PyTypeError::new_err(format!("{arg}: could not read as float64")))?;
    let ro = arr.readonly();
    let view = ro.as_array();
    if view.ndim() != ndim {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a {ndim}-D array, got shape {:?}",
            view.shape()
        )));
    }
    Ok((view.iter().copied().collect(), view.shape().to_vec()))
}

/// Reads a 1-D array of times (or any float/int sequence) as `f64`, without rounding to f32.
pub fn read_f64_vector(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Vec<f64>> {
    Ok(read_f64_array(obj, arg, 1)?.0)
}

/// Reads a 1-D array (or sequence) of non-negative integers; floats, bools and negative values
/// are a `TypeError` / `ValueError` naming `arg`.
pub fn read_counts(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Vec<usize>> {
    let np = obj.py().import("numpy")?;
    let arr = np.call_method1("asarray", (obj,))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    if kind != "i" && kind != "u" {
        return Err(PyTypeError::new_err(format!(
            "{arg}: expected an integer array, got dtype {}",
            arr.getattr("dtype")?
        )));
    }
    let arr = np.call_method1("asarray", (arr, "int64"))?;
    let arr = arr
        .cast::<PyArrayDyn<i64>>()
        .map_err(|_| PyTypeError::new_err(format!("{arg}: could not read as int64")))?;
    let ro = arr.readonly();
    let view = ro.as_array();
    if view.ndim() != 1 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a 1-D array, got shape {:?}",
            view.shape()
        )));
    }
    view.iter()
        .enumerate()
        .map(|(i, &v)| {
            usize::try_from(v)
                .map_err(|_| PyValueError::new_err(format!("{arg}: entry {i} is negative ({v})")))
        })
        .collect()
}

/// Reads a 2-D array `[rows, cols]`; a 1-D array is taken as one column when `allow_1d`.
pub fn read_matrix(
    obj: &Bound<'_, PyAny>,
    arg: &str,
    allow_1d: bool,
) -> PyResult<(Vec<f32>, usize, usize)> {
    let dims: &[usize] = if allow_1d { &[1, 2] } else { &[2] };
    let a = read_floats(obj, arg, dims)?;
    let (rows, cols) = match a.shape[..] {
        [r] => (r, 1),
        [r, c] => (r, c),
        _ => unreachable!("read_floats checked the number of dimensions"),
    };
    Ok((a.data, rows, cols))
}

/// Reads a 1-D array.
pub fn read_vector(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Vec<f32>> {
    Ok(read_floats(obj, arg, &[1])?.data)
}

/// A row-major `[rows, cols]` float32 numpy array that owns `data`.
pub fn to_matrix<'py>(
    py: Python<'py>,
    data: Vec<f32>,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let arr = Array2::from_shape_vec((rows, cols), data)
        .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
    Ok(arr.into_pyarray(py))
}

/// A 1-D float32 numpy array that owns `data`.
pub fn to_vector(py: Python<'_>, data: Vec<f32>) -> Bound<'_, PyArray1<f32>> {
    Array1::from_vec(data).into_pyarray(py)
}

/// The values (row-major, as `f64`) and shape of a float32/float64 numpy array; `None` for
/// anything else.
fn float_array_values(obj: &Bound<'_, PyAny>) -> PyResult<Option<(Vec<f64>, Vec<usize>)>> {
    fn read<T: numpy::Element + Copy + Into<f64>>(
        a: &Bound<'_, PyArrayDyn<T>>,
    ) -> PyResult<(Vec<f64>, Vec<usize>)> {
        let ro = a
            .try_readonly()
            .map_err(|e| PyValueError::new_err(format!("payload: cannot read array: {e}")))?;
        let view = ro.as_array();
        Ok((
            view.iter().map(|&v| v.into()).collect(),
            view.shape().to_vec(),
        ))
    }
    if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        return read(a).map(Some);
    }
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        return read(a).map(Some);
    }
    Ok(None)
}

/// Nested JSON lists of `data` with `shape` (a 0-d array is a bare number).
fn nested(data: &[f64], shape: &[usize], path: &str, offset: &mut usize) -> PyResult<Value> {
    match shape.split_first() {
        None => {
            let i = *offset;
            let v = json_number(data[i], || format!("{path}[{i}]"))?;
            *offset += 1;
            Ok(v)
        }
        Some((&n, rest)) => {
            let mut out = Vec::with_capacity(n);
            for _ in 0..n {
                out.push(nested(data, rest, path, offset)?);
            }
            Ok(Value::Array(out))
        }
    }
}

/// `x` as a JSON number; `path` (built only on error) names it in the message.
fn json_number(x: f64, path: impl FnOnce() -> String) -> PyResult<Value> {
    Number::from_f64(x).map(Value::Number).ok_or_else(|| {
        PyValueError::new_err(format!(
            "{}: non-finite float {x} cannot be logged as JSON",
            path()
        ))
    })
}

/// Deepest nesting of dicts and lists a log payload may have. Bounds the recursion of
/// [`to_json`], so a self-referencing dict (`d["s"] = d`) or a very deep one is a `ValueError`
/// rather than a stack overflow.
pub const MAX_PAYLOAD_DEPTH: usize = 64;

/// Converts a Python value (None, bool, int, float, str, dict with str keys, list, tuple,
/// numpy arrays and scalars) to JSON. `path` names the value in error messages; `depth` is the
/// nesting level of `obj` (0 for the payload itself), at most [`MAX_PAYLOAD_DEPTH`].
pub fn to_json(obj: &Bound<'_, PyAny>, path: &str, depth: usize) -> PyResult<Value> {
    if depth > MAX_PAYLOAD_DEPTH {
        return Err(PyValueError::new_err(format!(
            "{}: nested more than {MAX_PAYLOAD_DEPTH} levels deep (or it contains itself)",
            path.split('[').next().unwrap_or(path)
        )));
    }
    if obj.is_none() {
        Ok(Value::Null)
    } else if let Ok(b) = obj.cast::<PyBool>() {
        Ok(Value::Bool(b.is_true()))
    } else if obj.is_instance_of::<PyInt>() {
        if let Ok(v) = obj.extract::<i64>() {
            Ok(Value::from(v))
        } else if let Ok(v) = obj.extract::<u64>() {
            Ok(Value::from(v))
        } else {
            Err(PyValueError::new_err(format!(
                "{path}: integer does not fit in 64 bits"
            )))
        }
    } else if let Ok(f) = obj.cast::<PyFloat>() {
        json_number(f.value(), || path.to_owned())
    } else if let Ok(s) = obj.cast::<PyString>() {
        Ok(Value::String(s.to_str()?.to_owned()))
    } else if let Ok(d) = obj.cast::<PyDict>() {
        let mut map = Map::with_capacity(d.len());
        for (k, v) in d.iter() {
            let key = k.cast::<PyString>().map_err(|_| {
                PyTypeError::new_err(format!(
                    "{path}: dict keys must be str, got {}",
                    k.get_type()
                        .name()
                        .map(|n| n.to_string())
                        .unwrap_or_default()
                ))
            })?;
            let key = key.to_str()?.to_owned();
            let value = to_json(&v, &format!("{path}[{key:?}]"), depth + 1)?;
            map.insert(key, value);
        }
        Ok(Value::Object(map))
    } else if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let mut out = Vec::new();
        for (i, item) in obj.try_iter()?.enumerate() {
            out.push(to_json(&item?, &format!("{path}[{i}]"), depth + 1)?);
        }
        Ok(Value::Array(out))
    } else if let Some((data, shape)) = float_array_values(obj)? {
        nested(&data, &shape, path, &mut 0)
    } else if obj.is_instance_of::<PyUntypedArray>()
        || obj.hasattr("dtype")? && obj.hasattr("tolist")?
    {
        // other numpy arrays and numpy scalars
        to_json(&obj.call_method0("tolist")?, path, depth + 1)
    } else {
        Err(PyTypeError::new_err(format!(
            "{path}: cannot log a value of type {} as JSON",
            obj.get_type().name()?
        )))
    }
}

/// A log payload: a dict as it is, or a numpy array as `{"shape": [...], "data": [flat]}`.
pub fn payload_to_json(obj: &Bound<'_, PyAny>) -> PyResult<Value> {
    if obj.is_instance_of::<PyDict>() {
        return to_json(obj, "payload", 0);
    }
    if obj.is_instance_of::<PyUntypedArray>() {
        let (values, shape) = match float_array_values(obj)? {
            Some(v) => v,
            None => {
                let np = obj.py().import("numpy")?;
                let converted = np.call_method1("asarray", (obj, "float64")).map_err(|e| {
                    PyTypeError::new_err(format!("payload: array is not numeric: {e}"))
                })?;
                float_array_values(&converted)?.ok_or_else(|| {
                    PyTypeError::new_err("payload: could not read the array as float64")
                })?
            }
        };
        let mut data = Vec::with_capacity(values.len());
        for (i, &v) in values.iter().enumerate() {
            data.push(json_number(v, || format!("payload[{i}]"))?);
        }
        let shape: Vec<Value> = shape.iter().map(|&s| Value::from(s as u64)).collect();
        let mut map = Map::new();
        map.insert("shape".into(), Value::Array(shape));
        map.insert("data".into(), Value::Array(data));
        return Ok(Value::Object(map));
    }
    Err(PyTypeError::new_err(format!(
        "payload: expected a dict or a numpy array, got {}",
        obj.get_type().name()?
    )))
}
