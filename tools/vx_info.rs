fn main() {
    println!("{}", voxsim::version());
}
