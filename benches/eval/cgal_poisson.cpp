// CGAL Poisson surface reconstruction of an oriented point cloud: one peer of the evaluation bench.
//
//     cgal_poisson IN.ply|IN.xyz OUT.ply
//
// Reads points with normals (PLY with `nx ny nz`, or XYZ text `x y z nx ny nz`) and runs
// CGAL::poisson_surface_reconstruction_delaunay with its default parameters (sm_angle 20°,
// sm_radius 30, sm_distance 0.375, Manifold_with_boundary_tag) and the spacing that CGAL's own
// example uses: the average distance to the 6 nearest neighbours (compute_average_spacing).
// The surface mesher's random generator is seeded with 0, so a rerun gives the same mesh.
// Writes the mesh as binary LE PLY (`float x y z`, `element face` with `property list uchar int
// vertex_indices`; written here, not by CGAL's writer) and prints one JSON line: points,
// spacing, mesh size and the reconstruction time (spacing + reconstruction, without the I/O).
// Exits 1 when CGAL reports a failure (for example a solver that did not converge) or the mesh
// is empty.
//
// Built by benches/eval/setup.sh:
//   g++ -O2 -std=c++17 -DCGAL_EIGEN3_ENABLED -I/usr/include/eigen3 cgal_poisson.cpp -lgmp -lmpfr

#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/IO/read_points.h>
#include <CGAL/Random.h>
#include <CGAL/Surface_mesh.h>
#include <CGAL/compute_average_spacing.h>
#include <CGAL/poisson_surface_reconstruction.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <utility>
#include <vector>

typedef CGAL::Exact_predicates_inexact_constructions_kernel Kernel;
typedef Kernel::Point_3 Point;
typedef Kernel::Vector_3 Vector;
typedef std::pair<Point, Vector> PointWithNormal;
typedef CGAL::Surface_mesh<Point> Mesh;

// Binary LE PLY: `float x y z`, `property list uchar int vertex_indices`, the layout the data
// set's meshes and `medial-stream compare` use.
static bool write_mesh(const char* path, const Mesh& mesh) {
  std::ofstream out(path, std::ios::binary);
  out << "ply\nformat binary_little_endian 1.0\ncomment CGAL::poisson_surface_reconstruction_delaunay\n"
      << "element vertex " << mesh.number_of_vertices() << "\nproperty float x\nproperty float y\nproperty float z\n"
      << "element face " << mesh.number_of_faces() << "\nproperty list uchar int vertex_indices\nend_header\n";
  for (Mesh::Vertex_index v : mesh.vertices()) {
    const Point& p = mesh.point(v);
    float xyz[3] = {static_cast<float>(p.x()), static_cast<float>(p.y()), static_cast<float>(p.z())};
    out.write(reinterpret_cast<const char*>(xyz), sizeof xyz);
  }
  for (Mesh::Face_index f : mesh.faces()) {
    unsigned char n = 3;
    int32_t idx[3];
    int k = 0;
    for (Mesh::Vertex_index v : CGAL::vertices_around_face(mesh.halfedge(f), mesh)) {
      if (k == 3) return false;  // not a triangle: cannot happen for the surface mesher's output
      idx[k++] = static_cast<int32_t>(v.idx());
    }
    if (k != 3) return false;
    out.write(reinterpret_cast<const char*>(&n), 1);
    out.write(reinterpret_cast<const char*>(idx), sizeof idx);
  }
  return static_cast<bool>(out);
}

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: %s IN.ply|IN.xyz OUT.ply\n", argv[0]);
    return 2;
  }
  // The surface mesher's initial points are random; CGAL's default generator is seeded from the
  // clock, which makes every run a different mesh. A fixed seed makes it reproducible.
  CGAL::get_default_random() = CGAL::Random(0);
  std::vector<PointWithNormal> points;
  if (!CGAL::IO::read_points(argv[1], std::back_inserter(points),
                             CGAL::parameters::point_map(CGAL::First_of_pair_property_map<PointWithNormal>())
                                 .normal_map(CGAL::Second_of_pair_property_map<PointWithNormal>()))) {
    std::fprintf(stderr, "cannot read %s\n", argv[1]);
    return 1;
  }
  auto start = std::chrono::steady_clock::now();
  double spacing = CGAL::compute_average_spacing<CGAL::Sequential_tag>(
      points, 6, CGAL::parameters::point_map(CGAL::First_of_pair_property_map<PointWithNormal>()));
  Mesh mesh;
  bool ok = CGAL::poisson_surface_reconstruction_delaunay(
      points.begin(), points.end(), CGAL::First_of_pair_property_map<PointWithNormal>(),
      CGAL::Second_of_pair_property_map<PointWithNormal>(), mesh, spacing);
  double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  if (!ok || mesh.number_of_faces() == 0) {
    std::fprintf(stderr, "CGAL Poisson reconstruction failed on %s\n", argv[1]);
    return 1;
  }
  if (!write_mesh(argv[2], mesh)) {
    std::fprintf(stderr, "cannot write %s\n", argv[2]);
    return 1;
  }
  std::printf("{\"points\": %zu, \"spacing\": %.9g, \"vertices\": %zu, \"faces\": %zu, \"seconds\": %.3f}\n",
              points.size(), spacing, static_cast<size_t>(mesh.number_of_vertices()),
              static_cast<size_t>(mesh.number_of_faces()), seconds);
  return 0;
}
