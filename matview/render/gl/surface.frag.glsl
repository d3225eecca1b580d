// Shades the displaced material surface (surface.vert.glsl) with the GGX of ggx.glsl under one
// point light. The maps sit in a texture array as in relight.frag.glsl, three layers:
// (diffuse.rgb, roughness), (specular.rgb, unused), (normal.xyz, unused); texture row 0 is the
// top of the material. The plane's tangent frame is the world frame, so the map's normal is used
// as the world normal (the height is integrated from the same normals).
uniform sampler2DArray maps;
uniform vec3 light_pos;
uniform vec3 camera_pos;
uniform float exposure;
uniform float inv_gamma;

in vec2 uv;
in vec3 position;
out vec4 color;

void main() {
    vec4 diffuse_roughness = texture(maps, vec3(uv, 0.0));
    vec3 specular = texture(maps, vec3(uv, 1.0)).rgb;
    vec3 normal = texture(maps, vec3(uv, 2.0)).xyz;
    vec3 wi = safe_normalize(light_pos - position);
    vec3 wo = safe_normalize(camera_pos - position);
    vec3 radiance = clamp(shade_ggx(diffuse_roughness.rgb, specular, diffuse_roughness.a, normal, wi, wo) * exposure,
                          0.0, 1.0);
    color = vec4(pow(radiance, vec3(inv_gamma)), 1.0);
}
