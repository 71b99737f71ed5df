//! Reading tensors back from the device. Always asynchronous: WebGPU cannot block.

use burn::tensor::{Int, Tensor};

use crate::error::{Error, Result};

pub async fn floats<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    let data = t.into_data_async().await.map_err(|e| Error::Backend(format!("{e:?}")))?;
    Ok(data.iter::<f32>().collect())
}

pub async fn ints<const D: usize>(t: Tensor<D, Int>) -> Result<Vec<i64>> {
    let data = t.into_data_async().await.map_err(|e| Error::Backend(format!("{e:?}")))?;
    Ok(data.iter::<i64>().collect())
}
