use crate::common::*;
use decisionnce::Tensor;

#[test]
fn upload_download_roundtrip() {
    let data = random(1, 1000, -1.0, 1.0);
    let t = upload(&data, &[10, 100]);
    assert_eq!(t.to_vec().unwrap(), data);
    let z = Tensor::zeros(&gpu(), &[3, 5]).unwrap();
    assert_eq!(z.to_vec().unwrap(), vec![0.0; 15]);
}
