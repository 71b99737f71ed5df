//! Reading tensors back from the device. Always asynchronous: WebGPU cannot block.

use burn::tensor::{Int, Tensor};

use crate::error::{Error, Result};

pub async fn floats<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    let data = t.into_data_async().await.map_err(|e| Error::Backend(format!("{e:?}")))?;
    data.try_into_vec_as::<f32>().map_err(|e| Error::Backend(format!("{e:?}")))
}

pub async fn ints<const D: usize>(t: Tensor<D, Int>) -> Result<Vec<i64>> {
    let data = t.into_data_async().await.map_err(|e| Error::Backend(format!("{e:?}")))?;
    data.try_into_vec_as::<i64>().map_err(|e| Error::Backend(format!("{e:?}")))
}
