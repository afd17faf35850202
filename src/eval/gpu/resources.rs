//! What every compute pipeline here builds the same way: its bind-group layout entries and its
//! buffers (shaders/evaluate.wgsl, shaders/margins.wgsl, shaders/ga.wgsl).

/// A compute-stage buffer binding of type `ty`.
pub(crate) fn binding_entry(
    binding: u32,
    ty: wgpu::BufferBindingType,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// A compute-stage storage buffer binding.
pub(crate) fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    binding_entry(binding, wgpu::BufferBindingType::Storage { read_only })
}

/// An unmapped buffer of at least `size` bytes, rounded up to a whole number of 4-byte words
/// (wgpu's copy alignment; a zero-sized binding is invalid).
pub(crate) fn buffer(
    device: &wgpu::Device,
    label: &str,
    size: u64,
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size.max(4).next_multiple_of(4),
        usage,
        mapped_at_creation: false,
    })
}
