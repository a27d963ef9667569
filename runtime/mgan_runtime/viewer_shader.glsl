#version 300 es
// The image model of mgan_runtime.render (render_flash), per pixel, term for term:
// decode ((t+1)/2)^2.2, alpha = rho^2, normal (x, y, sqrt(max(1 - x^2 - y^2, 1e-6)))
// normalized (mgan_runtime.maps.normal_z2); GGX D = a^2 / (pi ((n.h)^2 (a^2-1) + 1)^2 + 1e-6) with 1 - (n.h)^2 = |n x h|^2;
// Schlick F in spherical-Gaussian form; Smith-Schlick G with k = alpha/2 + 1e-6; specular
// D F G / (4 n.v n.l + 1e-6); diffuse albedo/pi (1 - F0); L = I f n.l / d^2;
// output clamp(L, 1e-6, 1)^(1/2.2). Maps arrive as uint16 (t = v / 65535 * 2 - 1), one texel
// per pixel (the canvas has the maps' size, times uTile when tiled); pixel (i, j) is at
// x = ((j+0.5)/W - 0.5 uTile) S, y = -((i+0.5)/H - 0.5 uTile) S cm (image row 0 is +y), and
// reads the texel (i mod H, j mod W): the material repeated uTile x uTile, centred.
precision highp float;
precision highp int;
precision highp usampler2D;

uniform usampler2D uMaps0;   // albedo r, g, b (channels 0-2)
uniform usampler2D uMaps1;   // normal x, y, roughness (channels 3-5)
uniform usampler2D uMaps2;   // specular r, g, b (channels 6-8)
uniform vec3 uCam;           // camera, cm
uniform vec3 uLight;         // light, cm
uniform vec3 uPower;         // intensity per channel (light power x 2^exposure)
uniform vec2 uSize;          // W, H in pixels (of the maps)
uniform int uTile;           // repeats per side: 1, or 3 for the tiled view
uniform float uImageSize;    // material width, cm
uniform int uMode;           // 0 full, 1 diffuse only, 2 specular only, 3 normals as colours
uniform int uNormalMap;      // 0: flat normal (0, 0, 1)
uniform int uCollocated;     // camera == light: h = v, v.h = 1 (as the numpy renderer)
out vec4 outColor;

const float EPS = 1e-6;
const float PI = 3.14159265358979;
const float GAMMA = 2.2;
const float NORMAL_Z2_MIN = 1e-6;   // z^2 = max(1 - x^2 - y^2, 1e-6)
const float FRESNEL_A = -5.55473;
const float FRESNEL_B = -6.98316;

vec3 encoded(uvec3 v) {
  return clamp(vec3(v) * (2.0 / 65535.0) - 1.0, -1.0, 1.0);
}

float lin(float t) {                 // ((t + 1) / 2) ^ 2.2, 0 below -1
  float b = max((t + 1.0) * 0.5, 0.0);
  return b > 0.0 ? pow(b, GAMMA) : 0.0;
}

vec3 lin3(vec3 t) { return vec3(lin(t.r), lin(t.g), lin(t.b)); }

vec3 unitTo(vec3 pos, vec3 p, out float d2) {
  vec3 d = pos - p;
  d2 = dot(d, d);
  return d * (1.0 / sqrt(d2));
}

void main() {
  int mapW = int(uSize.x), mapH = int(uSize.y);
  int j = int(gl_FragCoord.x);
  int i = mapH * uTile - 1 - int(gl_FragCoord.y);
  ivec2 ij = ivec2(j % mapW, i % mapH);
  vec3 ta = encoded(texelFetch(uMaps0, ij, 0).rgb);
  vec3 tn = encoded(texelFetch(uMaps1, ij, 0).rgb);
  vec3 ts = encoded(texelFetch(uMaps2, ij, 0).rgb);

  vec3 albedo = lin3(ta);
  vec3 f0 = lin3(ts);
  float rho = lin(tn.z);
  float alpha = rho * rho;
  float a2 = alpha * alpha;

  vec3 n = vec3(0.0, 0.0, 1.0);
  if (uNormalMap != 0) {
    float r2 = tn.x * tn.x + tn.y * tn.y;
    float uz2 = max(1.0 - r2, NORMAL_Z2_MIN);
    n = vec3(tn.x, tn.y, sqrt(uz2)) * inversesqrt(r2 + uz2);
  }
  if (uMode == 3) {
    outColor = vec4(clamp((n + 1.0) * 0.5, 0.0, 1.0), 1.0);
    return;
  }

  float half_ = 0.5 * float(uTile);
  vec3 p = vec3(((float(j) + 0.5) / uSize.x - half_) * uImageSize,
                -((float(i) + 0.5) / uSize.y - half_) * uImageSize, 0.0);
  float d2;
  vec3 v = unitTo(uCam, p, d2);
  vec3 l, h;
  float w;
  if (uCollocated != 0) {
    l = v;
    h = v;
    w = exp2(FRESNEL_A + FRESNEL_B);
  } else {
    l = unitTo(uLight, p, d2);
    h = v + l;
    h = h * (1.0 / max(length(h), 1e-12));
    float vh = max(dot(v, h), 0.0);
    w = exp2((FRESNEL_A * vh + FRESNEL_B) * vh);
  }
  float ndv = dot(n, v);
  float nv = max(ndv, 0.0);
  float ndl = dot(n, l);
  float nl = max(ndl, 0.0);
  float ndh = dot(n, h);
  vec3 c = cross(n, h);
  float s2 = ndh > 0.0 ? dot(c, c) : 1.0;           // 1 - (n.h)^2, n.h clamped at 0
  float bb = s2 * (1.0 - a2) + a2;                   // (n.h)^2 (a^2 - 1) + 1
  float D = a2 / (PI * bb * bb + EPS);
  float k = alpha * 0.5 + EPS;
  float G = (nv / (nv * (1.0 - k) + k)) * (nl / (nl * (1.0 - k) + k));
  float Q = 4.0 * nv * nl + EPS;
  float Sp = D * G / Q;
  vec3 F = f0 + (1.0 - f0) * w;
  vec3 kd = albedo * (1.0 - f0) * (1.0 / PI);
  vec3 fr = uMode == 1 ? kd : (uMode == 2 ? Sp * F : Sp * F + kd);
  vec3 L = fr * (nl * (1.0 / d2)) * uPower;
  outColor = vec4(pow(clamp(L, 1e-6, 1.0), vec3(1.0 / 2.2)), 1.0);
}
