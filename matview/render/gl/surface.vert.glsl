// A grid of (side × side) vertices over the material, displaced by the height texture; the
// grid is drawn as triangles from gl_VertexID alone (no vertex buffer), once per tile
// (gl_InstanceID over tiles × tiles copies of the material, together spanning [-1, 1]²).
// Vertex (row i, column j) samples the maps at pixel centre ((j + 0.5)/side, (i + 0.5)/side) and sits
// at x = 2j/(side - 1) - 1, y = 1 - 2i/(side - 1), so tiles meet without a gap.
uniform sampler2D height;
uniform int side;
uniform int tiles;
uniform float height_scale;
uniform mat4 view_projection;

out vec2 uv;
out vec3 position;

const ivec2 CORNERS[6] = ivec2[6](ivec2(0, 0), ivec2(1, 0), ivec2(1, 1), ivec2(0, 0), ivec2(1, 1), ivec2(0, 1));

void main() {
    int quad = gl_VertexID / 6;
    ivec2 corner = CORNERS[gl_VertexID % 6];
    int row = quad / (side - 1) + corner.y;
    int column = quad % (side - 1) + corner.x;
    uv = vec2((float(column) + 0.5) / float(side), (float(row) + 0.5) / float(side));
    ivec2 tile = ivec2(gl_InstanceID % tiles, gl_InstanceID / tiles);
    vec2 grid = vec2(float(column), float(row)) / float(side - 1);
    vec2 plane = vec2(2.0 * grid.x - 1.0 + 2.0 * float(tile.x), 1.0 - 2.0 * grid.y - 2.0 * float(tile.y));
    plane = (plane + float(tiles - 1) * vec2(-1.0, 1.0)) / float(tiles);
    float z = texture(height, uv).r * height_scale / float(tiles);
    position = vec3(plane, z);
    gl_Position = view_projection * vec4(position, 1.0);
}
