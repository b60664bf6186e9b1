"""The previewer (`bake preview`): the runtime's GPU side, on moderngl (headless through EGL on Mesa llvmpipe,
or a real GPU): hierarchical-Z culling (`culling`) that must reproduce `bake.visibility.hzb`'s decisions."""
