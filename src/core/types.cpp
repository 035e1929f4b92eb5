#include "insmos/types.hpp"

namespace insmos {

const char* class_name(ObjectClass cls) {
  switch (cls) {
    case ObjectClass::kCar: return "Car";
    case ObjectClass::kPedestrian: return "Pedestrian";
    case ObjectClass::kCyclist: return "Cyclist";
  }
  return "?";
}

std::optional<ObjectClass> parse_class(std::string_view name) {
  for (std::size_t k = 0; k < kNumObjectClasses; ++k) {
    const auto cls = static_cast<ObjectClass>(k);
    if (name == class_name(cls)) return cls;
  }
  return std::nullopt;
}

}  // namespace insmos
