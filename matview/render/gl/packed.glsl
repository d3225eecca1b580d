// One pixel's maps packed into an RGBA32UI texel, as `renderer._packed_texels` writes them (the
// live path here, and the browser's relit cards in matview.app.browser_relight):
//   x: diffuse r, g, b as 11, 11, 10-bit unorm      y: specular r, g, b, the same
//   z: unit normal x, y as 16-bit unorm of n·0.5+0.5 (z ≥ 0 rebuilt)   w: roughness, float bits

vec3 unpack_11_11_10(uint bits) {
    return vec3(float(bits & 2047u) / 2047.0, float((bits >> 11) & 2047u) / 2047.0, float(bits >> 22) / 1023.0);
}

void unpack_maps(uvec4 packed_texel, out vec3 diffuse, out vec3 specular, out vec3 normal, out float roughness) {
    diffuse = unpack_11_11_10(packed_texel.x);
    specular = unpack_11_11_10(packed_texel.y);
    vec2 normal_xy = vec2(float(packed_texel.z & 65535u), float(packed_texel.z >> 16)) / 65535.0 * 2.0 - 1.0;
    normal = vec3(normal_xy, sqrt(max(0.0, 1.0 - dot(normal_xy, normal_xy))));
    roughness = uintBitsToFloat(packed_texel.w);
}

// The surface point of pixel `texel` (column, row from the top) of a size² material spanning [-1, 1]².
vec3 material_position(ivec2 texel, int size) {
    return vec3(2.0 * (float(texel.x) + 0.5) / float(size) - 1.0, 1.0 - 2.0 * (float(texel.y) + 0.5) / float(size), 0.0);
}
